"""Every factor type's analytic Jacobians against numerical differentiation, on the manifold."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import yaml

from schemas.load import load_problem
from schemas.problem import Problem
from service.graph import compile_problem
from tests.jacobian_harness import jacobian_mismatch, random_values

TOL = 1e-5


def _problem(name: str, edit=None) -> Problem:
    data = yaml.safe_load(open(f"problems/{name}.yaml"))
    if edit:
        edit(data)
    return Problem.model_validate(data)


def _universal(d: dict) -> None:
    d["model"] = {"type": "universal"}
    d["controls"] = {
        "omega": {"dim": 3, "min": [-3, -3, -3], "max": [3, 3, 3]},
        "acc": {"dim": 3, "min": [-15, -15, 0], "max": [15, 15, 25]},
    }
    for f in d["factors"]:
        if f["type"] in ("control_rate", "control_reference"):
            f["sigma"] = [0.5] * 6


CASES = {
    "circle_vcbf": lambda: _problem("circle"),
    "static_cylinder_cbf": lambda: _problem("static_obstacle"),
    "multi_vcbf_geofence": lambda: _problem("multi_obstacle"),
    "attitude": lambda: _problem("attitude"),
    "universal_vcbf": lambda: _problem("circle", _universal),
    "explicit_dynamics_sigma": lambda: _problem(
        "hover",
        lambda d: d["factors"].__setitem__(
            0, {"type": "dynamics", "sigma": {"R": 0.01, "p": [0.01, 0.02, 0.03], "v": 0.05}}
        ),
    ),
}


def _place_obstacles_near(compiled, values: gtsam.Values, rng: np.random.Generator) -> None:
    """Put every obstacle slot close to its step's position, moving, so hinges switch on."""
    for slots in compiled.obstacle_slots.values():
        for i, slot in enumerate(slots):
            k = i % (compiled.steps + 1)
            p = values.atPoint3(compiled.state_keys[k]["p"])
            slot.center[:] = p + rng.normal(size=3) * 0.8
            slot.velocity[:] = rng.normal(size=3) * 2.0  # v_o != 0: a moving obstacle
            slot.d_safe = 0.5 + rng.uniform(0.0, 1.0)


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_factor_matches_numerical_jacobian(case: str) -> None:
    compiled = compile_problem(CASES[case]())
    rng = np.random.default_rng(7)
    active: dict[str, int] = {}
    seen: set[str] = set()
    for _ in range(6):
        values = random_values(compiled, rng, spread=0.8)
        _place_obstacles_near(compiled, values, rng)
        checked: set[int] = set()
        for entry in compiled.catalogue:
            if entry.index in checked:  # every obstacle's CBF row at a step is one factor
                continue
            checked.add(entry.index)
            factor = compiled.graph.at(entry.index)
            seen.add(entry.kind)
            err = factor.error(values)
            if entry.kind in compiled.hinge_kinds:
                if err < 1e-10:
                    continue
                active[entry.kind] = active.get(entry.kind, 0) + 1
            mismatch = jacobian_mismatch(factor, values)
            assert mismatch < TOL, f"{case}: {entry.name} Jacobian off by {mismatch:.2e}"
    for kind in seen & compiled.hinge_kinds:
        assert active.get(kind, 0) >= 3, f"{case}: too few active {kind} samples: {active}"


def test_cases_cover_every_factor_type() -> None:
    kinds = set()
    for make in CASES.values():
        kinds |= {e.kind for e in compile_problem(make()).catalogue}
    assert kinds >= {
        "initial",
        "dynamics",
        "reference",
        "terminal",
        "control_reference",
        "control_rate",
        "control_bounds",
        "cbf",
        "vcbf",
        "geofence",
    }


def test_harness_catches_a_wrong_jacobian() -> None:
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)

    def error(_, values, H):
        p = values.atVector(1)
        if H is not None:
            H[0] = 2.0 * np.eye(3)  # true derivative of p**2 is diag(2p)
        return p * p

    values = gtsam.Values()
    values.insert(1, np.array([0.3, -1.2, 2.0]))
    assert jacobian_mismatch(gtsam.CustomFactor(noise, [1], error), values) > 0.1


@pytest.mark.parametrize("case", ["circle_vcbf", "multi_vcbf_geofence", "static_cylinder_cbf"])
def test_batched_evaluation_equals_direct(case: str) -> None:
    compiled = compile_problem(CASES[case]())
    rng = np.random.default_rng(3)
    values = random_values(compiled, rng, spread=0.8)
    _place_obstacles_near(compiled, values, rng)
    graph = compiled.graph
    direct = [graph.at(e.index).linearize(values).jacobian() for e in compiled.catalogue]
    compiled.batch.prepare(values, jacobians=True)
    try:
        batched = [graph.at(e.index).linearize(values).jacobian() for e in compiled.catalogue]
    finally:
        compiled.batch.disarm()
    for e, (A1, b1), (A2, b2) in zip(compiled.catalogue, direct, batched, strict=True):
        np.testing.assert_allclose(A2, A1, rtol=1e-9, atol=1e-9, err_msg=e.name)
        np.testing.assert_allclose(b2, b1, rtol=1e-9, atol=1e-9, err_msg=e.name)


def test_vcbf_thrust_jacobian_with_moving_obstacle_and_paper_eq25() -> None:
    """Our dr/dT is -gamma n^T R e3 / m; the paper's eq. (25) has an extra factor alpha."""
    problem = load_problem("problems/circle.yaml")
    compiled = compile_problem(problem)
    vc = next(e for e in compiled.catalogue if e.kind == "vcbf" and e.step == 3)
    factor = compiled.graph.at(vc.index)
    rng = np.random.default_rng(11)
    alpha = problem.factor("vcbf").alpha
    gamma = problem.factor("vcbf").gamma
    mass = problem.model.mass
    sigma = problem.factor("vcbf").sigma
    for _ in range(50):
        values = random_values(compiled, rng, spread=0.5)
        keys = compiled.state_keys[3]
        p = values.atPoint3(keys["p"])
        slot = compiled.obstacle_slots["ball"][3]
        slot.center[:] = p + np.array([0.6, 0.1, 0.2])
        slot.velocity[:] = [-2.4, 0.3, 0.0]
        slot.d_safe = 0.5
        if factor.error(values) > 1e-6:
            break
    else:
        pytest.fail("no active vcbf sample")
    assert jacobian_mismatch(factor, values) < TOL
    A, _ = factor.linearize(values).jacobian()
    dT = np.asarray(A)[0, -1] * sigma  # unwhitened d r / d T (last column: thrust)
    R = values.atRot3(keys["R"]).matrix()
    n = (p - slot.center) / np.linalg.norm(p - slot.center)
    ours = -gamma * float(n @ R[:, 2]) / mass
    paper = gamma * alpha * float(n @ R[:, 2]) / mass
    assert dT == pytest.approx(ours, rel=1e-9)
    assert abs(dT - paper) > 1e-3 * max(1.0, abs(paper))


def test_reported_residuals_equal_gtsam_factor_errors() -> None:
    from service.solver import Solver

    solver = Solver(_problem("multi_obstacle"))
    rng = np.random.default_rng(5)
    values = random_values(solver.compiled, rng, spread=0.8)
    _place_obstacles_near(solver.compiled, values, rng)
    reported = solver._residuals(values)
    graph = solver.compiled.graph
    sharing: dict[int, int] = {}
    for e in solver.compiled.catalogue:
        sharing[e.index] = sharing.get(e.index, 0) + 1
    vcbf_index = next(e.index for e in solver.compiled.catalogue if e.kind == "vcbf")
    assert sharing[vcbf_index] == len(solver.problem.obstacles)  # one vCBF factor per step
    for name, entries in solver.compiled.grouped().items():
        sq = 0.0
        for e in entries:
            w = np.asarray(graph.at(e.index).whitenedError(values))
            sq += w[e.row] ** 2 if sharing[e.index] > 1 else float(w @ w)
        assert reported[name] == pytest.approx(np.sqrt(sq), rel=1e-9, abs=1e-12), name
