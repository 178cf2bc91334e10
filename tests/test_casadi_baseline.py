"""The CasADi/IPOPT baseline solves graphmpc's problem: same dynamics, weights and barriers."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml

from bench.casadi_baseline import CasadiMpc, closed_loop
from schemas.load import load_problem
from schemas.problem import Problem
from service.manifolds import exp_so3, matrix_to_quat, quat_to_matrix
from service.models import make_model
from service.solver import Solver

CIRCLE = Path(__file__).resolve().parents[1] / "problems" / "circle.yaml"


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
            "velocity": [0.3, -0.2, 0.1],
        }
    )
    d["geofence"] = {"type": "box", "min": [-1.8, -3.0, 0.2], "max": [3.0, 1.9, 1.05]}
    return Problem.model_validate(d)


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


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return exp_so3(rng.normal(0.0, 1.0, 3))


# ----------------------------------------------------------------------- same discretisation


@pytest.mark.parametrize("kind", ["quadrotor", "universal"])
def test_step_matches_the_models_step(kind: str) -> None:
    d = _circle_dict()
    if kind == "universal":
        d["model"] = {"type": "universal", "mass": 1.2}
        d["controls"] = {
            "omega": {"dim": 3, "min": [-3.0] * 3, "max": [3.0] * 3},
            "acc": {"dim": 3, "min": [-20.0] * 3, "max": [20.0] * 3},
        }
        d["factors"][3]["sigma"] = 1.0
        d["factors"][4]["sigma"] = 0.5
    problem = Problem.model_validate(d)
    mpc = CasadiMpc(problem)
    model = make_model(problem.model)
    rng = np.random.default_rng(1)
    dt = problem.horizon.dt
    for omega_scale in (0.0, 1e-9, 2.0):  # the Exp map at, next to and away from zero
        R = _random_rotation(rng)
        p, v = rng.normal(0.0, 1.0, 3), rng.normal(0.0, 2.0, 3)
        u = rng.normal(0.0, 5.0, mpc.m)
        u[:3] *= omega_scale
        R1, p1, v1 = model.step(R, p, v, u, dt)
        x = mpc.layout.pack({"R": R, "p": p, "v": v})
        x1 = np.asarray(mpc._step(x, u)).ravel()
        np.testing.assert_allclose(quat_to_matrix(x1[:4]), R1, atol=1e-12)
        np.testing.assert_allclose(x1[4:7], p1, atol=1e-12)
        np.testing.assert_allclose(x1[7:10], v1, atol=1e-12)
    if kind == "universal":
        out = closed_loop(mpc, 20)
        assert out["statuses"] == {"converged": 20}
        assert out["rmse_m"] < 0.2


def test_attitude_step_and_slew() -> None:
    problem = _attitude_problem()
    mpc = CasadiMpc(problem)
    model = make_model(problem.model)
    rng = np.random.default_rng(2)
    R, w, tau = _random_rotation(rng), rng.normal(0.0, 1.0, 3), rng.normal(0.0, 0.1, 3)
    R1, w1 = model.step(R, w, tau, 0.1)
    x1 = np.asarray(mpc._step(mpc.layout.pack({"R": R, "omega": w}), tau)).ravel()
    np.testing.assert_allclose(quat_to_matrix(x1[:4]), R1, atol=1e-12)
    np.testing.assert_allclose(x1[4:7], w1, atol=1e-12)
    out = closed_loop(mpc, 25)
    assert set(out["statuses"]) <= {"converged", "acceptable"}
    res = mpc.solve({"R": [1.0, 0.0, 0.0, 0.0], "omega": [0.0, 0.0, 0.0]}, 0.0)
    assert np.all(np.abs(res.controls) <= 0.05 + 1e-9)


# --------------------------------------------------------------- same weights, same barriers


def test_cost_and_barriers_equal_graphmpcs_factors() -> None:
    """On a perturbed trajectory: the NLP cost equals the graph's least-squares error, and each
    barrier constraint f equals the graphmpc hinge max(-f, 0) of the same name."""
    problem = _every_barrier()
    mpc, gm = CasadiMpc(problem), Solver(problem)
    N, dt, t = problem.horizon.steps, problem.horizon.dt, 1.6
    ref = mpc.reference.window(t, dt, N + 1)
    x0 = {
        "R": matrix_to_quat(ref[0]["R"]),
        "p": list(ref[0]["p"] + [0.05, -0.1, 0.02]),
        "v": list(ref[0]["v"] + [0.3, 0.2, -0.1]),
    }
    sol = gm.solve(x0, t)  # sets graphmpc's priors and obstacle slots for this t
    rng = np.random.default_rng(0)
    U = np.array([np.concatenate([c["omega"], c["thrust"]]) for c in sol.controls])
    U += rng.normal(0.0, 0.3, U.shape)
    X = [mpc.layout.pack({c: np.asarray(v) for c, v in x0.items()})]
    for s in sol.states[1:]:
        q = np.asarray(s["R"]) + rng.normal(0.0, 0.05, 4)
        X.append(
            np.concatenate(
                [
                    q / np.linalg.norm(q),
                    np.asarray(s["p"]) + rng.normal(0.0, 0.1, 3),
                    np.asarray(s["v"]) + rng.normal(0.0, 0.3, 3),
                ]
            )
        )
    w = np.hstack([U, np.array(X[1:])]).ravel()
    P = mpc._parameters(X[0], t, ref, mpc.reference.controls(ref, dt), None)

    values = gtsam.Values()
    keys, ukeys = gm.compiled.state_keys, gm.compiled.control_keys
    for k, x in enumerate(X):
        values.insert(keys[k]["R"], gtsam.Rot3(quat_to_matrix(x[:4])))
        values.insert(keys[k]["p"], x[4:7])
        values.insert(keys[k]["v"], x[7:10])
    for k in range(N):
        values.insert(ukeys[k], U[k])
    graph = gm.compiled.graph
    least_squares = ("reference", "terminal", "control_reference", "control_rate")
    expected = sum(
        graph.at(f.index).error(values) for f in gm.compiled.catalogue if f.kind in least_squares
    )
    assert float(mpc._cost(w, P)) == pytest.approx(expected, rel=1e-9)

    g = np.asarray(mpc._g(w, P)).ravel()
    by_name = {f.name: f for f in gm.compiled.catalogue}
    barrier_rows = [i for i, n in enumerate(mpc.g_names) if not n.startswith("dynamics")]
    graph_barriers = [n for n, f in by_name.items() if f.kind in ("cbf", "vcbf", "geofence")]
    assert sorted(mpc.g_names[i] for i in barrier_rows) == sorted(graph_barriers)
    violated = 0
    for i in barrier_rows:
        entry = by_name[mpc.g_names[i]]
        hinge = graph.at(entry.index).unwhitenedError(values)[entry.row]
        violated += g[i] < 0
        assert max(-g[i], 0.0) == pytest.approx(hinge, abs=1e-8), mpc.g_names[i]
    assert violated > 10  # the comparison saw active barriers too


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
    assert all(abs(np.linalg.norm(s["R"]) - 1.0) < 1e-6 for s in res.states)


def test_closed_loop_tracks_and_never_enters_the_shell(circle: Problem, mpc: CasadiMpc) -> None:
    """60 ticks (3 s) carry the vehicle past the ball that sits on the circle at t = 2.1 s."""
    mpc.reset()
    model, dt = make_model(circle.model), circle.horizon.dt
    ball = circle.obstacles[0]
    shell = ball.radius + circle.factor("vcbf").margin
    R = quat_to_matrix(circle.initial_state["R"])
    p, v = np.array(circle.initial_state["p"]), np.array(circle.initial_state["v"])
    closest, worst_error = math.inf, 0.0
    for i in range(60):
        t = i * dt
        res = mpc.solve({"R": matrix_to_quat(R), "p": list(p), "v": list(v)}, t)
        assert res.ok, (i, res.status, res.message)
        lo, hi = mpc.u_lo, mpc.u_hi
        assert np.all(res.controls >= lo - 1e-9) and np.all(res.controls <= hi + 1e-9)
        R, p, v = model.step(R, p, v, res.controls[0], dt)
        closest = min(closest, float(np.linalg.norm(p - np.array(ball.center))))
        worst_error = max(
            worst_error, float(np.linalg.norm(p - mpc.reference.kinematics(t + dt).p))
        )
    assert closest >= shell - 1e-3
    assert closest < shell + 0.3  # it went around the ball, not far away from it
    assert worst_error < 0.8
    assert float(np.linalg.norm(p - mpc.reference.kinematics(60 * dt).p)) < 0.3


def test_nan_state_is_a_failed_status(circle: Problem, mpc: CasadiMpc) -> None:
    state = {k: list(v) for k, v in circle.initial_state.items()}
    state["p"][1] = float("nan")
    res = mpc.solve(state, 0.0)
    assert res.status == "invalid_state"
    assert not res.ok
    assert res.controls.shape == (0, circle.control_dim)
    # the controller is still usable afterwards
    assert mpc.solve(circle.initial_state, 0.0).ok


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
    assert soft.ns == len([n for n in mpc.g_names[: mpc.block_g] if n.startswith("vcbf")])
    mpc.reset()
    a, b = mpc.solve(circle.initial_state, 0.0), soft.solve(circle.initial_state, 0.0)
    assert a.converged and b.converged
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-3)


def test_reference_override_equals_the_problems_reference(circle: Problem, mpc: CasadiMpc) -> None:
    N, dt = circle.horizon.steps, circle.horizon.dt
    window = mpc.reference.window(0.5, dt, N + 1)
    wire = [{"R": matrix_to_quat(r["R"]), "p": list(r["p"]), "v": list(r["v"])} for r in window]
    state = {"R": wire[0]["R"], "p": wire[0]["p"], "v": wire[0]["v"]}
    mpc.reset()
    a = mpc.solve(state, 0.5)
    mpc.reset()
    b = mpc.solve(state, 0.5, reference=wire)
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-6)
