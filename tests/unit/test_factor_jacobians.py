"""Every compiled factor of problems covering every manifold, factor kind and integrator: its
Jacobians against central differences along the retraction, armed (all-steps kernel) and
disarmed (single-step kernel), and the two paths bit for bit equal."""

from __future__ import annotations

import functools
import math

import gtsam
import numpy as np
import pytest
import yaml

from schemas.factors import HINGE_KINDS
from schemas.problem import Problem
from service import parameters
from service.manifolds import manifold
from service.solver import Solver
from tests.unit.jacobian_harness import (
    MANIFOLDS,
    Report,
    armed_and_direct,
    check_jacobians,
    key_manifolds,
    linearized,
    mismatch,
    numeric_jacobian,
    place_obstacles_near,
    random_values,
)

TOL = 1e-5
SAMPLES = 3
T0 = 0.7  # solve time: the per-step times and reference context are not those of t = 0


# -------------------------------------------------------------------------------- problems
def shipped(name: str, integrator: str | None = None) -> dict:
    with open(f"problems/{name}.yaml") as f:
        data = yaml.safe_load(f)
    if integrator is not None:  # a preset's model takes an integrator too
        data["name"] = f"{name}_{integrator}"
        data["model"]["integrator"] = integrator
    return data


UNICYCLE = "[v * (1 + 0.1 * pose.x), 0.1 * w, w - 0.3 * sin(pose.theta)]"  # body twist


def unicycle_twist(pose: gtsam.Pose2, v: float, w: float) -> np.ndarray:
    return np.array([v * (1 + 0.1 * pose.x()), 0.1 * w, w - 0.3 * np.sin(pose.theta())])


def unicycle(integrator: str) -> dict:
    """SE2 unicycle: 2-D discs (cbf), 2-D half-planes (geofence), every generic factor."""
    return {
        "name": f"unicycle_{integrator}",
        "model": {
            "type": "expression",
            "position": "pose",
            "dynamics": {"pose": UNICYCLE},
            "integrator": integrator,
        },
        "state": {"pose": "SE2"},
        "controls": {
            "v": {"dim": 1, "min": [-0.3], "max": [1.2]},
            "w": {"dim": 1, "min": [-1.5], "max": [1.5]},
        },
        "horizon": {"steps": 6, "dt": 0.1},
        "reference": {
            "type": "waypoints",
            "points": [{"t": 0.0, "position": [0.0, 0.0]}, {"t": 3.0, "position": [2.0, 1.0]}],
        },
        "factors": [
            {"type": "dynamics", "sigma": {"pose": [0.01, 0.02, 0.03]}},
            {"type": "reference", "sigma": {"pose": [0.1, 0.1, 0.5]}},
            {"type": "terminal", "sigma": {"pose": [0.05, 0.05, 0.3]}},
            {"type": "control_reference", "sigma": [2.0, 2.0]},
            {"type": "control_rate", "sigma": [0.2, 0.3]},
            {"type": "control_bounds", "sigma": 0.01},
            {"type": "cbf", "alpha": 2.0, "margin": 0.1, "sigma": 0.02},
            {"type": "geofence", "alpha": 1.5, "margin": 0.1, "sigma": 0.05},
            {
                "type": "expression",
                "name": "track",
                "residual": "pose.t - ref.position - 0.5 * t * ref.velocity",
                "sigma": [0.2, 0.3],
            },
            {
                "type": "expression",
                "name": "effort",
                "residual": "[v * cos(pose.theta), w * wrap(pose.theta - ref.yaw)]",
                "sigma": 0.5,
            },
            {
                "type": "expression",
                "name": "park",
                "residual": "pose.R @ [1, 0] - [1, 0]",
                "sigma": 1.0,
                "steps": "terminal",
            },
            {
                "type": "inequality",
                "name": "speed",
                "expr": "v * cos(pose.theta) + 0.2 * pose.x",
                "upper": 0.4,
                "lower": -0.2,
                "sigma": 0.1,
            },
            {
                "type": "inequality",
                "name": "window",
                "expr": "[pose.x, pose.y * pose.y]",
                "lower": [-0.5, 0.2],
                "sigma": [0.1, 0.2],
                "steps": [1, 3],
            },
            {
                "type": "barrier",
                "name": "corridor",
                "h": "2 - pose.y ** 2 - 0.5 * pose.x",
                "alpha": 1.0,
                "sigma": 0.05,
            },
        ],
        "obstacles": [
            {"name": "rock", "shape": "cylinder", "center": [1.0, 0.2], "radius": 0.35},
            {
                "name": "cart",
                "shape": "sphere",
                "center": [0.5, -0.5],
                "radius": 0.3,
                "velocity": [0.3, 0.1],
            },
        ],
        "geofence": {
            "type": "halfspaces",
            "planes": [
                {"normal": [1.0, 0.0], "offset": 1.0},
                {"normal": [-1.0, -1.0], "offset": 1.0},
                {"normal": [0.3, 1.0], "offset": 0.5},
            ],
        },
        "initial_state": {"pose": [0.0, 0.0, 0.0]},
    }


def pendulum(integrator: str) -> dict:
    """SO2 + R1: a damped pendulum, generic factors on the angle's group value and its rate."""
    return {
        "name": f"pendulum_{integrator}",
        "model": {
            "type": "expression",
            "parameters": {"k": 0.4, "g": 9.81, "l": 1.5},
            "dynamics": {"angle": "rate", "rate": "torque - k * rate - g / l * sin(angle)"},
            "integrator": integrator,
        },
        "state": {"angle": "SO2", "rate": "R1"},
        "controls": {"torque": {"dim": 1, "min": [-1.0], "max": [1.0]}},
        "horizon": {"steps": 6, "dt": 0.05},
        "reference": {"type": "setpoint", "state": {"angle": [3.0], "rate": [0.0]}},
        "factors": [
            {"type": "dynamics", "sigma": {"angle": 0.01, "rate": 0.05}},
            {"type": "reference", "sigma": {"angle": 0.3, "rate": 1.0}},
            {"type": "terminal", "sigma": {"angle": 0.1, "rate": 0.5}},
            {"type": "control_reference", "sigma": 1.0},
            {"type": "control_rate", "sigma": 0.5},
            {"type": "control_bounds", "sigma": 0.01},
            {
                "type": "expression",
                "name": "tip",
                "residual": "l * angle.R @ [0, -1] - [0.5, 0.2] + 0.1 * torque * [1, t]",
                "sigma": 0.1,
            },
            {
                "type": "inequality",
                "name": "spin",
                "expr": "rate * cos(angle.theta)",
                "upper": 0.5,
                "lower": -0.5,
                "sigma": 0.1,
            },
            {
                "type": "barrier",
                "name": "upright",
                "h": "cos(angle) + 0.3 * rate",
                "alpha": 2.0,
                "sigma": 0.1,
            },
        ],
        "initial_state": {"angle": [0.0], "rate": [0.0]},
    }


def rigid_se3(integrator: str) -> dict:
    """SE3 driven by its body twist [omega, v]: 3-D spheres and cylinders, a box geofence."""
    return {
        "name": f"rigid_se3_{integrator}",
        "model": {
            "type": "expression",
            "position": "X",
            "dynamics": {
                "X": "[omega[0], omega[1], omega[2], vel[0], vel[1], vel[2] + 0.1 * X.t[2]]"
            },
            "integrator": integrator,
        },
        "state": {"X": "SE3"},
        "controls": {
            "omega": {"dim": 3, "min": [-1.0] * 3, "max": [1.0] * 3},
            "vel": {"dim": 3, "min": [-2.0] * 3, "max": [2.0] * 3},
        },
        "horizon": {"steps": 5, "dt": 0.1},
        "reference": {
            "type": "line",
            "start": [0.0, 0.0, 1.0],
            "end": [3.0, 0.0, 1.0],
            "speed": 0.5,
        },
        "factors": [
            {"type": "dynamics", "sigma": {"X": [0.01, 0.01, 0.01, 0.02, 0.02, 0.02]}},
            {"type": "reference", "sigma": {"X": [0.3, 0.3, 0.3, 0.1, 0.1, 0.1]}},
            {"type": "terminal", "sigma": {"X": 0.1}},
            {"type": "control_reference", "sigma": 1.0},
            {"type": "control_rate", "sigma": 0.5},
            {"type": "control_bounds", "sigma": 0.01},
            {"type": "cbf", "alpha": 2.0, "margin": 0.1, "sigma": 0.02},
            {"type": "geofence", "alpha": 1.0, "margin": 0.1, "sigma": 0.05},
            {
                "type": "expression",
                "name": "track",
                "residual": "X.t - ref.position + 0.1 * t * X.R @ e3",
                "sigma": 0.2,
            },
            {
                "type": "inequality",
                "name": "tilt",
                "expr": "X.R[2, 2]",
                "lower": 0.5,
                "sigma": 0.1,
            },
            {
                "type": "barrier",
                "name": "floor",
                "h": "X.t[2] - 0.3 + 0.2 * X.R[2, 2]",
                "alpha": 1.0,
                "sigma": 0.05,
            },
        ],
        "obstacles": [
            {"name": "ball", "shape": "sphere", "center": [1.0, 0.0, 1.0], "radius": 0.4},
            {
                "name": "post",
                "shape": "cylinder",
                "center": [2.0, 0.5, 0.0],
                "radius": 0.3,
                "velocity": [0.0, -0.2, 0.0],
            },
        ],
        "geofence": {"type": "box", "min": [-1.0, -1.0, 0.2], "max": [1.0, 1.0, 2.0]},
        "initial_state": {"X": [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]},
    }


def double_integrator(integrator: str) -> dict:
    """R3 position and velocity: the vCBF in 3-D (a moving sphere and a cylinder)."""
    dynamics = (
        {"type": "dynamics", "sigma_acc": 0.5, "sigma_omega": 0.1}
        if integrator == "eq10"
        else {"type": "dynamics", "sigma": {"p": 0.01, "v": [0.02, 0.02, 0.05]}}
    )
    return {
        "name": f"double_integrator_{integrator}",
        "model": {
            "type": "expression",
            "parameters": {"c": 0.2},
            "dynamics": {"p": "v", "v": "a - c * v * norm(v)"},
            "integrator": integrator,
        },
        "state": {"p": "R3", "v": "R3"},
        "controls": {"a": {"dim": 3, "min": [-3.0] * 3, "max": [3.0] * 3}},
        "horizon": {"steps": 6, "dt": 0.1},
        "reference": {"type": "circle", "radius": 1.5, "speed": 1.0, "height": 1.0},
        "factors": [
            dynamics,
            {"type": "reference", "sigma": {"p": 0.1, "v": 0.5}},
            {"type": "terminal", "sigma": {"p": 0.05, "v": 0.3}},
            {"type": "control_reference", "sigma": 1.0},
            {"type": "control_rate", "sigma": 0.5},
            {"type": "control_bounds", "sigma": 0.01},
            {"type": "vcbf", "alpha": 2.0, "gamma": 0.4, "margin": 0.1, "sigma": 0.02},
            {"type": "cbf", "alpha": 1.0, "sigma": 0.05, "obstacles": ["pillar"]},
            {
                "type": "expression",
                "name": "track",
                "residual": "p - ref.position + 0.05 * t * ref.velocity + 0.01 * a",
                "sigma": 0.2,
            },
        ],
        "obstacles": [
            {
                "name": "ball",
                "shape": "sphere",
                "center": [1.5, 0.0, 1.0],
                "radius": 0.3,
                "motion": {"type": "elliptical", "semi_axes": [1.0, 0.5], "speed": 1.0},
            },
            {
                "name": "pillar",
                "shape": "cylinder",
                "center": [0.0, 1.5, 0.0],
                "radius": 0.3,
                "velocity": [0.2, 0.0, 0.0],
            },
        ],
        "initial_state": {"p": [1.5, 0.0, 1.0], "v": [0.0, 1.0, 0.0]},
    }


INTEGRATORS = ("euler", "rk4", "eq10")
CASES = {
    "circle": lambda: shipped("circle"),
    "multi_obstacle": lambda: shipped("multi_obstacle"),
    "attitude": lambda: shipped("attitude"),
    "moving_obstacle": lambda: shipped("moving_obstacle"),
    "circle_euler": lambda: shipped("circle", "euler"),
    "attitude_rk4": lambda: shipped("attitude", "rk4"),
    **{f"unicycle_{i}": functools.partial(unicycle, i) for i in INTEGRATORS},
    **{f"pendulum_{i}": functools.partial(pendulum, i) for i in INTEGRATORS},
    **{f"rigid_se3_{i}": functools.partial(rigid_se3, i) for i in INTEGRATORS},
    **{f"double_integrator_{i}": functools.partial(double_integrator, i) for i in INTEGRATORS},
}
# per case: spread of translations / R<n> components, so that geofences and hinges trip
SCALES = {
    "multi_obstacle": {"p": 4.0, "v": 2.0},
    **{f"{name}_{i}": 1.5 for name in ("rigid_se3", "unicycle") for i in INTEGRATORS},
}


def set_targets(s: Solver, values: gtsam.Values) -> None:
    """The prior families' targets as a solve at T0 sets them: x_0 (here slightly off the
    sampled x_0, so its prior's rows are not all zero), the reference and its controls."""
    p = s.problem
    dt, N = p.horizon.dt, p.horizon.steps
    ref_states = s.reference.window_arrays(T0, dt, N + 1)
    x0 = {
        c: s.manifolds[c].retract(x, np.full(s.manifolds[c].dim, 1e-3))
        for c, x in state_at(s, values, 0).items()
    }
    parameters.set_targets(
        s.program, s.manifolds, x0, ref_states, s.reference.controls_array(ref_states, N + 1, dt)
    )


@functools.cache
def solver(case: str) -> Solver:
    return Solver(Problem.model_validate(CASES[case]()))


def state_at(s: Solver, values: gtsam.Values, k: int) -> dict:
    """Step k's state, component by component, read out of gtsam `values`."""
    out = {}
    for c, key in s.compiled.state_keys[k].items():
        m = s.manifolds[c]
        out[c] = m.gtsam.point(m.gtsam.at(values, key))
    return out


def sample(case: str, seed: int) -> gtsam.Values:
    """Random values and fresh per-solve parameters; from the second sample on, obstacles sit
    next to the sampled positions (the first keeps the solver's own predictions)."""
    s = solver(case)
    compiled = s.compiled
    rng = np.random.default_rng(seed)
    values = random_values(compiled, rng, SCALES.get(case, 1.0))
    parameters.set_times(s.program, s.problem, s.reference, T0)
    set_targets(s, values)
    s._predict_obstacles(T0, None)
    if seed % SAMPLES:
        place_obstacles_near(compiled, values, rng)
    return values


def coverage(case: str) -> set[tuple[str, str, str]]:
    """(manifold, factor kind, integrator) triples of a case's compiled graph."""
    p = solver(case).problem
    kinds = {e.kind for e in solver(case).compiled.catalogue}
    return {(m, k, p.expression_model.integrator) for m in p.state.values() for k in kinds}


# ----------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("case", sorted(CASES))
def test_every_factor_matches_central_differences(case: str) -> None:
    compiled = solver(case).compiled
    report = Report()
    for seed in range(SAMPLES):
        check_jacobians(compiled, sample(case, seed), report, TOL)
    assert not report.failures, f"{case}: " + "; ".join(report.failures[:10])
    # hinge factors: the check is vacuous unless some of their rows are active
    for kind in set(report.factors) & HINGE_KINDS:
        assert report.active_rows[kind] >= 3, f"{case}: {kind} active rows {report.active_rows}"
        assert report.active_rows[kind] < report.rows[kind] or kind == "control_bounds", (
            f"{case}: every {kind} row active: the inactive side is untested"
        )


@pytest.mark.parametrize("case", sorted(CASES))
def test_armed_kernel_equals_direct_evaluation(case: str) -> None:
    compiled = solver(case).compiled
    mans = key_manifolds(compiled)
    names = {e.index: e.name for e in compiled.catalogue}
    for seed in range(2):
        values = sample(case, seed + 10)
        for index, (A1, b1), (A2, b2) in armed_and_direct(compiled, values):
            # the kernel whitens in C, the direct path in numpy: equal to rounding
            np.testing.assert_allclose(A2, A1, rtol=1e-12, atol=1e-12, err_msg=names[index])
            np.testing.assert_allclose(b2, b1, rtol=1e-12, atol=1e-12, err_msg=names[index])
    # the armed rows against central differences too, at the last sample
    compiled.prepare(values)
    with compiled.kernel_rows():
        armed = {i: linearized(compiled.graph.at(i), values)[0] for i in set(names)}
    for index, A in armed.items():
        N = numeric_jacobian(compiled.graph.at(index), values, mans)
        assert mismatch(A, N) < TOL, names[index]


@pytest.mark.parametrize("controls", ["random", "zero"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_jacobians_on_a_rollout(case: str, controls: str) -> None:
    """States rolled out by the model's own step: every dynamics residual is ~0, so (euler, rk4)
    its Log runs in the small-angle branch, and with zero controls Exp does too: where a
    converged solve linearises, and where random points never go."""
    s = solver(case)
    compiled = s.compiled
    rng = np.random.default_rng(21)
    values = random_values(compiled, rng, SCALES.get(case, 1.0))
    us = []
    for key in compiled.control_keys:  # within the bounds: a rollout that stays finite
        u = np.concatenate(
            [
                rng.uniform(c.min or [-1.0] * c.dim, c.max or [1.0] * c.dim)
                for c in s.problem.controls.values()
            ]
        )
        us.append(u * (controls != "zero"))
        values.update(key, us[-1])
    states = s._rollout(state_at(s, values, 0), us, T0)
    for k, state in enumerate(states):
        for c, key in compiled.state_keys[k].items():
            values.update(key, compiled.manifolds[c].gtsam.value(state[c]))
    parameters.set_times(s.program, s.problem, s.reference, T0)
    set_targets(s, values)
    s._predict_obstacles(T0, None)
    place_obstacles_near(compiled, values, rng)
    report = Report()
    check_jacobians(compiled, values, report, TOL)
    assert not report.failures, f"{case}: " + "; ".join(report.failures[:10])
    for e in compiled.catalogue:
        if e.kind == "dynamics":
            r = np.asarray(compiled.graph.at(e.index).whitenedError(values))[e.rows]
            assert np.max(np.abs(r)) < 1e-6, (e.name, r)
    for _, (A1, b1), (A2, b2) in armed_and_direct(compiled, values):
        np.testing.assert_allclose(A2, A1, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b2, b1, rtol=1e-12, atol=1e-12)


def test_cases_cover_every_manifold_factor_kind_and_integrator() -> None:
    triples = set().union(*(coverage(c) for c in CASES))
    manifolds = {m for m, _, _ in triples}
    kinds = {k for _, k, _ in triples}
    integrators = {i for _, _, i in triples}
    assert manifolds == set(MANIFOLDS)
    assert kinds == {
        "initial", "dynamics", "reference", "terminal", "control_reference", "control_rate",
        "control_bounds", "cbf", "vcbf", "geofence", "expression", "inequality", "barrier",
    }  # fmt: skip
    assert integrators == set(INTEGRATORS)
    # every manifold under every integrator's dynamics factor
    for m in MANIFOLDS:
        for i in INTEGRATORS:
            assert (m, "dynamics", i) in triples, (m, i)
    # every hinge kind on a 2-D and a 3-D position
    for kind, mans in {"cbf": ("SE2", "SE3"), "geofence": ("SE2", "R3"), "vcbf": ("R3",)}.items():
        for m in mans:
            assert any(t[0] == m and t[1] == kind for t in triples), (kind, m)


@pytest.mark.parametrize("make", [lambda: shipped("attitude"), lambda: pendulum("eq10")])
def test_eq11_noise_is_rejected_or_positive_definite(make) -> None:
    data = make()
    data["factors"][0] = {"type": "dynamics", "sigma_acc": 0.5, "sigma_omega": 0.1}
    try:
        problem = Problem.model_validate(data)
    except ValueError:
        return  # rejected with a message: fine
    fam = Solver(problem).program.families[0]
    assert np.all(np.isfinite(fam.whiten)), np.diag(fam.whiten)


def test_harness_catches_a_left_perturbation_jacobian() -> None:
    """r = R e1 on SO3: right Jacobian -R [e1]x passes, the left one -[R e1]x fails."""
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
    e1 = np.array([1.0, 0.0, 0.0])

    def factor(left: bool) -> gtsam.CustomFactor:
        def error(_, values, H):
            R = values.atRot3(1).matrix()
            if H is not None:
                H[0] = -_hat(R @ e1) if left else -R @ _hat(e1)
            return R @ e1

        return gtsam.CustomFactor(noise, [1], error)

    values = gtsam.Values()
    values.insert(1, gtsam.Rot3.Expmap(np.array([0.3, -1.1, 0.7])))
    mans = {1: manifold("SO3")}
    for left, bad in ((False, False), (True, True)):
        f = factor(left)
        A, _ = linearized(f, values)
        assert (mismatch(A, numeric_jacobian(f, values, mans)) > 0.1) == bad


def test_expression_residual_reads_the_reference_and_time() -> None:
    """`pose.t - ref.position - 0.5 t ref.velocity` at every step against numpy, both paths."""
    s = solver("unicycle_rk4")
    compiled = s.compiled
    values = sample("unicycle_rk4", 1)
    dt = s.problem.horizon.dt
    ctx = s.reference.context(T0, dt, s.problem.horizon.steps + 1)
    entries = [e for e in compiled.catalogue if e.name.startswith("track[")]
    assert [e.step for e in entries] == list(range(1, s.problem.horizon.steps + 1))
    sigma = np.array([0.2, 0.3])
    want = {}
    for e in entries:
        pose = values.atPose2(compiled.state_keys[e.step]["pose"])
        t = ctx["context.t"][e.step]
        assert t == pytest.approx(T0 + e.step * dt)
        p_ref, v_ref = ctx["context.position"][:, e.step], ctx["context.velocity"][:, e.step]
        r = np.array([pose.x(), pose.y()]) - p_ref - 0.5 * t * v_ref
        want[e.index, e.rows.start, e.rows.stop] = r / sigma
        got = np.asarray(compiled.graph.at(e.index).whitenedError(values))[e.rows]
        np.testing.assert_allclose(got, r / sigma, rtol=1e-12, atol=1e-12)
    compiled.prepare(values)
    with compiled.kernel_rows():
        for (index, a, b_), w in want.items():
            _, b = linearized(compiled.graph.at(index), values)
            np.testing.assert_allclose(-b[a:b_], w, rtol=1e-12, atol=1e-12)


def test_unicycle_euler_dynamics_is_gtsam_between() -> None:
    """Euler on SE2: r = Log((x_k Exp(dt f))^-1 x_{k+1}), i.e. gtsam's localCoordinates (held
    exactly, so not whitened: the file's sigma is unused)."""
    s = solver("unicycle_euler")
    compiled = s.compiled
    values = sample("unicycle_euler", 0)
    dt = s.problem.horizon.dt
    sigma = np.ones(3)
    for e in compiled.catalogue:
        if e.kind != "dynamics":
            continue
        k = e.step
        x0 = values.atPose2(compiled.state_keys[k]["pose"])
        x1 = values.atPose2(compiled.state_keys[k + 1]["pose"])
        v, w = values.atVector(compiled.control_keys[k])
        pred = x0.retract(dt * unicycle_twist(x0, v, w))
        want = np.asarray(pred.localCoordinates(x1)) / sigma
        got = np.asarray(compiled.graph.at(e.index).whitenedError(values))[e.rows]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_cbf_row_is_the_paper_hinge() -> None:
    """cbf on the SE2 unicycle: max(-(q.w/|q|^3 + alpha (1/d_s - 1/|q|)), 0) per obstacle."""
    s = solver("unicycle_rk4")
    compiled = s.compiled
    prog = compiled.program
    i = next(j for j, f in enumerate(prog.families) if f.kind == "cbf")
    fam, buf = prog.families[i], prog.params[i]
    values = sample("unicycle_rk4", 1)
    active = 0
    for j, k in enumerate(fam.steps):
        entry = next(e for e in compiled.catalogue if e.family == i and e.step == k)
        index = entry.index
        pose = values.atPose2(compiled.state_keys[k]["pose"])
        v, w = values.atVector(compiled.control_keys[k])
        p = np.array([pose.x(), pose.y()])
        pdot = pose.rotation().matrix() @ unicycle_twist(pose, v, w)[:2]
        want = []
        for o in range(len(fam.obstacles)):
            c, vo, ds = buf[5 * o : 5 * o + 2, j], buf[5 * o + 2 : 5 * o + 4, j], buf[5 * o + 4, j]
            q, rel = p - c, pdot - vo
            dist = math.hypot(*q)
            want.append(max(-(q @ rel / dist**3 + 2.0 * (1 / ds - 1 / dist)), 0.0) / 0.02)
        got = np.asarray(compiled.graph.at(index).whitenedError(values))[entry.block]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
        active += int(np.count_nonzero(got))
    assert active >= 2


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


@pytest.mark.parametrize("case", ["multi_obstacle", "unicycle_rk4"])
def test_reported_residuals_equal_gtsam_factor_errors(case: str) -> None:
    """Solver._residuals (the kernel's rows, per name) == the graph factors' whitened errors."""
    s = solver(case)
    compiled = s.compiled
    values = sample(case, 1)
    reported = s._residuals(values)
    assert not compiled.batch.armed
    for name, entries in compiled.grouped().items():
        sq = 0.0
        for e in entries:
            w = np.asarray(compiled.graph.at(e.index).whitenedError(values))
            sq += float(w[e.rows] @ w[e.rows]) if e.family is not None else float(w @ w)
        assert reported[name] == pytest.approx(math.sqrt(sq), rel=1e-9, abs=1e-12), name
