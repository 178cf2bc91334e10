"""The CasADi/IPOPT baseline solves graphmpc's problem: same dynamics, weights and barriers,
generated from the same expressions for any model (quadrotor, attitude, an SE(2) rover)."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml

from bench.casadi_baseline import CasadiMpc
from bench.casadi_loop import closed_loop
from schemas.load import load_problem
from schemas.problem import Problem
from service.compiler.program import Program
from service.manifolds import exp_so3
from service.solver import Solver
from tests.conftest import rover_dict

ROOT = Path(__file__).resolve().parents[2]
CIRCLE = ROOT / "problems" / "circle.yaml"


@pytest.fixture(scope="module")
def circle() -> Problem:
    return load_problem(CIRCLE)


@pytest.fixture(scope="module")
def mpc(circle: Problem) -> CasadiMpc:
    return CasadiMpc(circle)


def _circle_dict() -> dict:
    return yaml.safe_load(CIRCLE.read_text())


def _every_barrier() -> Problem:
    """circle.yaml plus a distance CBF, a moving cylinder and a geofence box."""
    d = _circle_dict()
    d["factors"] += [
        {"type": "cbf", "alpha": 1.5, "margin": 0.1, "sigma": 0.05},
        {"type": "geofence", "alpha": 1.0, "margin": 0.1, "sigma": 0.05},
    ]
    d["obstacles"].append(
        {
            "name": "pole",
            "shape": "cylinder",
            "center": [-1.0, 1.6, 0.0],
            "radius": 0.2,
            "motion": {"type": "constant_velocity", "velocity": [0.3, -0.2, 0.1]},
        }
    )
    d["geofence"] = {"type": "box", "min": [-1.8, -3.0, 0.2], "max": [3.0, 1.9, 1.05]}
    return Problem.model_validate(d)


def rover(generic: bool = False) -> Problem:
    """A unicycle on SE(2) (rk4) to a setpoint past a rock; `generic` adds a speed limit
    (inequality), a lane (barrier) and a heading preference (expression)."""
    factors = [
        {"type": "dynamics", "sigma": {"pose": 0.01}},
        {"type": "reference", "sigma": {"pose": [0.3, 0.3, 1.0]}},
        {"type": "terminal", "sigma": {"pose": [0.1, 0.1, 0.3]}},
        {"type": "control_reference", "sigma": 2.0},
        {"type": "control_rate", "sigma": 1.0},
        {"type": "control_bounds", "sigma": 0.01},
        {"type": "cbf", "alpha": 1.0, "margin": 0.1, "sigma": 0.05},
    ]
    if generic:
        factors += [
            {"type": "inequality", "name": "speed", "expr": "v", "upper": 0.6, "sigma": 0.01},
            {"type": "barrier", "name": "lane", "h": "1.2 - pose.y", "alpha": 1.0, "sigma": 0.05},
            {"type": "expression", "name": "heading", "residual": "pose.theta - 0.3", "sigma": 2.0},
        ]
    return Problem.model_validate(
        rover_dict(
            reference={"type": "setpoint", "state": {"pose": [2.0, 1.0, 0.0]}},
            factors=factors,
            obstacles=[{"name": "rock", "shape": "sphere", "center": [1.0, 0.6], "radius": 0.25}],
        )
    )


def _attitude_problem() -> Problem:
    return Problem.model_validate(
        {
            "name": "slew",
            "model": {"type": "rigid_body_attitude", "inertia": [0.02, 0.03, 0.04]},
            "state": {"R": "SO3", "omega": "R3"},
            "controls": {"torque": {"dim": 3, "min": [-0.05] * 3, "max": [0.05] * 3}},
            "horizon": {"steps": 15, "dt": 0.1},
            "reference": {
                "type": "attitude",
                "keyframes": [
                    {"t": 0.0, "q": [1.0, 0.0, 0.0, 0.0]},
                    {"t": 2.0, "q": [0.7071068, 0.0, 0.0, 0.7071068]},
                ],
            },
            "factors": [
                {"type": "dynamics", "sigma": {"R": 0.01, "omega": 0.01}},
                {"type": "reference", "sigma": {"R": 0.2, "omega": 0.5}},
                {"type": "control_reference", "sigma": 0.05},
                {"type": "control_bounds", "sigma": 0.01},
            ],
            "initial_state": {"R": [1.0, 0.0, 0.0, 0.0], "omega": [0.0, 0.0, 0.0]},
        }
    )


def _random_point(man: str, rng: np.random.Generator) -> np.ndarray:
    if man == "SO3":
        return exp_so3(rng.normal(0.0, 1.0, 3))
    return rng.normal(0.0, 1.0, int(man[1:]) if man.startswith("R") else 3)


# ----------------------------------------------------------------------- same discretisation


@pytest.mark.parametrize("which", ["circle", "attitude", "rover"])
def test_step_is_the_programs_step(which: str, circle: Problem) -> None:
    """The rollout / warm-start step is the compiled model's discrete step, at and away from
    zero rotation (the Taylor branches)."""
    problem = {"circle": circle, "attitude": _attitude_problem(), "rover": rover()}[which]
    mpc, prog = CasadiMpc(problem), Program(problem)
    rng = np.random.default_rng(1)
    for scale in (0.0, 1e-9, 2.0):
        x = {c: _random_point(m, rng) for c, m in problem.state.items()}
        u = rng.normal(0.0, 1.0, mpc.m) * scale
        a, b = mpc.step(x, u, 0.3), prog.step(x, u, 0.3)
        for c in problem.state:
            np.testing.assert_allclose(a[c], b[c], atol=1e-12)


# --------------------------------------------------------------- same weights, same barriers


def _values(gm: Solver, X: list[dict], U: np.ndarray) -> gtsam.Values:
    values = gtsam.Values()
    for k, x in enumerate(X):
        for c, key in gm.compiled.state_keys[k].items():
            values.insert(key, gm.manifolds[c].gtsam.value(x[c]))
    for k, key in enumerate(gm.compiled.control_keys):
        values.insert(key, U[k])
    return values


@pytest.mark.parametrize("which", ["every_barrier", "rover_generic"])
def test_cost_and_barriers_equal_graphmpcs_factors(which: str) -> None:
    """On a perturbed trajectory: the NLP's least-squares cost equals the graph's prior and
    control terms, and each hinge constraint a <= 0 is the graph's hinge row max(a, 0)."""
    problem = _every_barrier() if which == "every_barrier" else rover(generic=True)
    mpc, gm = CasadiMpc(problem), Solver(problem)
    N, dt, t = problem.horizon.steps, problem.horizon.dt, 1.6
    x0 = mpc.reference.window(t, dt, 1)[0] if which == "every_barrier" else None
    state = problem.initial_state
    if x0 is not None:
        state = {c: gm.manifolds[c].codec.encode(v) for c, v in x0.items()}
        state["p"] = list(np.asarray(state["p"]) + [0.05, -0.1, 0.02])
    sol = gm.solve(state, t)  # sets graphmpc's priors and parameter slots for this t
    rng = np.random.default_rng(0)
    names = list(problem.controls)
    U = np.array([np.concatenate([c[n] for n in names]) for c in sol.controls])
    U += rng.normal(0.0, 0.3, U.shape)
    if which == "rover_generic":
        U[:, 0] = rng.normal(0.6, 0.3, N)  # about half the steps over the speed limit
    X = []
    for s in sol.states:
        x = {}
        for c, m in gm.manifolds.items():
            x[c] = m.retract(m.codec.decode(s[c]), rng.normal(0.0, 0.1 if X else 0.0, m.dim))
        X.append(x)
    ref = mpc.reference.window(t, dt, N + 1)
    P = mpc._parameters(t, X, ref, mpc.reference.controls(ref, dt), None)
    w = np.concatenate([U.ravel(), np.zeros(mpc.n_delta + mpc.ns)])  # δ = 0: X = X̄

    values = _values(gm, X, U)
    graph, catalogue = gm.compiled.graph, gm.compiled.catalogue
    least_squares = {"reference", "terminal", "control_reference", "control_rate"}
    expected = 0.0
    for f in catalogue:  # compiled rows sit in their step's stage; the control rate is C++
        if f.kind not in least_squares:
            continue
        if f.family is None:
            expected += graph.at(f.index).error(values)
        else:
            r = np.asarray(graph.at(f.index).whitenedError(values))[f.rows]
            expected += 0.5 * float(r @ r)
    assert float(mpc._cost(w, P)) == pytest.approx(expected, rel=1e-9)
    if which == "rover_generic":  # the expression factor is a penalty in the objective
        penalty = 0.0
        for f in catalogue:  # its rows of the step's stage (whitened there)
            if f.kind == "expression":
                r = np.asarray(graph.at(f.index).whitenedError(values))[f.rows]
                penalty += 0.5 * float(r @ r)
        nlp_f = ca_objective(mpc, w, P)
        assert nlp_f == pytest.approx(expected + penalty)

    g = np.asarray(mpc._g(w, P)).ravel()
    by_name = {f.name: f for f in catalogue}
    rows = [i for i, n in enumerate(mpc.g_names) if not n.startswith("dynamics")]
    hinges = {"cbf", "vcbf", "geofence", "inequality", "barrier"}
    assert sorted(mpc.g_names[i] for i in rows) == sorted(
        n for n, f in by_name.items() if f.kind in hinges
    )
    prog = gm.compiled.program

    def raw(entry) -> np.ndarray:
        """The entry's family rows at its step, unwhitened (a stage holds them whitened)."""
        fam = prog.families[entry.family]
        w = np.asarray(graph.at(entry.index).whitenedError(values))[entry.block]
        return np.linalg.solve(fam.whiten, w), entry.block.start

    violated = 0
    for i in rows:
        entry = by_name[mpc.g_names[i]]
        r, offset = raw(entry)
        hinge = r[entry.rows.start - offset]
        violated += g[i] > 0
        assert max(g[i], 0.0) == pytest.approx(hinge, abs=1e-8), mpc.g_names[i]
    assert violated > 3  # the comparison saw active barriers too
    # and the dynamics rows are the graph's dynamics factors' residuals
    for k in range(N):
        entry = by_name[f"dynamics[{k}]"]
        r, _ = raw(entry)
        np.testing.assert_allclose(
            g[[i for i, n in enumerate(mpc.g_names) if n == entry.name]], r, atol=1e-9
        )


def ca_objective(mpc: CasadiMpc, w: np.ndarray, P: np.ndarray) -> float:
    import casadi as ca

    return float(ca.Function("f", [mpc._nlp["x"], mpc._nlp["p"]], [mpc._nlp["f"]])(w, P))


# ----------------------------------------------------------------------------- closed loop


def test_first_control_is_graphmpcs_hover_like_control(circle: Problem, mpc: CasadiMpc) -> None:
    mpc.reset()
    res = mpc.solve(circle.initial_state, 0.0)
    assert res.ok, res.message
    g_sol = Solver(circle).solve(circle.initial_state, 0.0)
    mg = circle.model.mass * circle.model.gravity
    assert abs(res.controls[0, 3] - mg) < 2.0
    assert abs(res.controls[0, 3] - g_sol.controls[0]["thrust"][0]) < 0.5
    np.testing.assert_allclose(res.controls[0, :3], g_sol.controls[0]["omega"], atol=0.2)
    assert res.control(0)["thrust"] == [float(res.controls[0, 3])]
    assert len(res.states) == circle.horizon.steps + 1
    assert res.states[0]["p"] == circle.initial_state["p"]
    assert all(abs(np.linalg.norm(s["R"]) - 1.0) < 1e-9 for s in res.states)


def test_closed_loop_tracks_and_keeps_out_of_the_shell(circle: Problem, mpc: CasadiMpc) -> None:
    """60 ticks (3 s) on the RK4 plant carry the vehicle past the ball on the circle."""
    mpc.reset()
    out = closed_loop(mpc, 60)
    assert out["statuses"] == {"converged": 60}
    margin = circle.factor("vcbf").margin
    assert margin - 0.02 < out["min_clearance_m"] < margin + 0.3  # around it, not far off
    assert out["rmse_m"] < 0.4


def test_attitude_slew_converges_within_the_torque_limits() -> None:
    mpc = CasadiMpc(_attitude_problem())
    out = closed_loop(mpc, 25)
    assert set(out["statuses"]) <= {"converged", "acceptable"}
    assert out["tracking"] == "attitude"
    res = mpc.solve({"R": [1.0, 0.0, 0.0, 0.0], "omega": [0.0, 0.0, 0.0]}, 0.0)
    assert np.all(np.abs(res.controls) <= 0.05 + 1e-9)


def test_rover_on_se2_reaches_the_setpoint_around_the_rock() -> None:
    from bench.closed_loop import casadi_controller, run
    from service.compiler import lie

    problem = rover(generic=True)
    mpc = CasadiMpc(problem)
    assert lie._coefficients.__module__ == "service.compiler.lie"  # the AD-safe swap is undone
    res = mpc.solve(problem.initial_state, 0.0)  # cold: u = 0, so every twist has w = 0
    assert res.converged, res.message
    assert np.all(res.controls[:, 0] <= 0.6 + 1e-6)  # the inequality is a hard constraint
    assert all(s["pose"][1] <= 1.2 + 1e-6 for s in res.states)  # and so is the lane barrier
    result = run(problem, casadi_controller(problem), "casadi", 60)
    assert result.failures == 0
    assert result.tracking == "position"
    assert result.tracking_errors[-1] < 0.15  # at (2, 1)
    assert min(result.clearances) > 0.0


def test_nan_state_is_a_failed_status(circle: Problem, mpc: CasadiMpc) -> None:
    state = {k: list(v) for k, v in circle.initial_state.items()}
    state["p"][1] = float("nan")
    res = mpc.solve(state, 0.0)
    assert res.status == "invalid_state"
    assert not res.ok
    assert res.controls.shape == (0, circle.control_dim)
    assert mpc.solve(circle.initial_state, 0.0).ok  # the controller is still usable


def test_warm_start_shift_and_reset(circle: Problem, mpc: CasadiMpc) -> None:
    mpc.reset()
    first = mpc.solve(circle.initial_state, 0.0)
    # the next tick from the predicted x_1: the shifted plan is nearly optimal already
    again = mpc.solve(first.states[1], circle.horizon.dt)
    assert again.ok
    assert again.iterations <= first.iterations
    mpc.reset()
    cold = mpc.solve(circle.initial_state, 0.0)
    assert cold.iterations == first.iterations
    np.testing.assert_allclose(cold.controls, first.controls, atol=1e-9)


def test_soft_barriers_option_matches_when_inactive(circle: Problem, mpc: CasadiMpc) -> None:
    """soft_barriers=True (graphmpc's hinge cost through slacks) = hard when nothing is active."""
    soft = CasadiMpc(circle, soft_barriers=True)
    assert soft.ns == sum(n.startswith("vcbf") for n in mpc.g_names)
    mpc.reset()
    a, b = mpc.solve(circle.initial_state, 0.0), soft.solve(circle.initial_state, 0.0)
    assert a.converged and b.converged
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-3)


def test_reference_override_equals_the_problems_reference(circle: Problem, mpc: CasadiMpc) -> None:
    N, dt = circle.horizon.steps, circle.horizon.dt
    window = mpc.reference.window(0.5, dt, N + 1)
    mans = mpc.manifolds
    wire = [{c: mans[c].codec.encode(v) for c, v in r.items()} for r in window]
    state = dict(wire[0])
    mpc.reset()
    a = mpc.solve(state, 0.5)
    mpc.reset()
    b = mpc.solve(state, 0.5, reference=wire)
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-6)
