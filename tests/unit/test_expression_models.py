"""The shipped expression-model problems fly their task in closed loop.

The plant is the model's own continuous dynamics (`Program.continuous`) integrated by RK4 on the
manifold with substeps, so the solver's discrete integrator is not its own plant.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.load import load_problem
from schemas.problem import Problem
from service.manifolds import manifold
from service.reference import ReferenceTrajectory
from service.solver import Solver

pytestmark = pytest.mark.timeout(120)

FILES = ["rover", "car", "cartpole", "quadrotor_expression"]
BOUND_TOL = 1e-3  # control bounds and the steering limit are hinges: soft, but stiff


def _path(name: str) -> str:
    return f"problems/{name}.yaml"


def _plant_step(program, mans, x: dict, u: np.ndarray, t: float, dt: float, substeps: int = 4):
    """RK4 of the continuous dynamics on the manifold: x ⊞ h (k1 + 2 k2 + 2 k3 + k4) / 6."""
    h = dt / substeps

    def moved(p: dict, k: dict, a: float) -> dict:
        return {c: mans[c].retract(p[c], a * k[c]) for c in p}

    for i in range(substeps):
        s = t + i * h
        k1 = program.continuous(x, u, s)
        k2 = program.continuous(moved(x, k1, h / 2), u, s + h / 2)
        k3 = program.continuous(moved(x, k2, h / 2), u, s + h / 2)
        k4 = program.continuous(moved(x, k3, h), u, s + h)
        x = moved(x, {c: (k1[c] + 2 * k2[c] + 2 * k3[c] + k4[c]) / 6 for c in x}, h)
    return x


def _fly(problem, seconds: float, solver: Solver | None = None):
    """Closed loop at the horizon's dt: [(t, state, u_0, status)], the last entry without u."""
    solver = solver or Solver(problem)
    mans = {c: manifold(m) for c, m in problem.state.items()}
    x = {c: mans[c].codec.decode(v) for c, v in problem.initial_state.items()}
    dt = problem.horizon.dt
    log = []
    for i in range(round(seconds / dt)):
        t = i * dt
        sol = solver.solve({c: mans[c].codec.encode(x[c]) for c in x}, t)
        u = np.concatenate([np.ravel(sol.controls[0][c]) for c in problem.controls])
        log.append((t, x, u, sol.status))
        x = _plant_step(solver.program, mans, x, u, t, dt)
    log.append((round(seconds / dt) * dt, x, None, None))
    return log


def _within_bounds(problem, log) -> None:
    lo = np.concatenate([c.min for c in problem.controls.values()])
    hi = np.concatenate([c.max for c in problem.controls.values()])
    u = np.array([e[2] for e in log[:-1]])
    assert np.all(u >= lo - BOUND_TOL) and np.all(u <= hi + BOUND_TOL), (u.min(0), u.max(0))
    # the paths run inside the obstacles' safety distance: the soft CBF rows are bent now and
    # then (status constraint_violation, still flown); the bounds above hold to BOUND_TOL
    assert {e[3] for e in log[:-1]} <= {"ok", "converged", "max_iterations", "constraint_violation"}


def test_rover_reaches_last_waypoint_around_the_discs() -> None:
    problem = load_problem(_path("rover"))
    log = _fly(problem, 19.0)
    goal = np.array(problem.reference.points[-1].position)
    final = log[-1][1]["pose"]
    assert np.linalg.norm(final[:2] - goal) < 0.3, final
    for o in problem.obstacles:
        clearance = min(np.linalg.norm(e[1]["pose"][:2] - o.center) for e in log) - o.radius
        assert clearance > 0.0, (o.name, clearance)
    # the discs are close enough to the path to matter: the reference itself runs inside the
    # safety distance of each
    ref = ReferenceTrajectory(problem)
    for o in problem.obstacles:
        d = min(np.linalg.norm(ref.kinematics(t).p[:2] - o.center) for t in np.arange(0, 16, 0.1))
        assert d < o.radius + problem.factor("cbf").margin
    _within_bounds(problem, log)


def test_car_turns_and_stops_at_the_goal_within_the_steering_limit() -> None:
    problem = load_problem(_path("car"))
    log = _fly(problem, 11.0)
    goal = np.array(problem.reference.points[-1].position)
    final = log[-1][1]
    assert np.linalg.norm(final["pose"][:2] - goal) < 0.3, final
    assert abs(final["pose"][2] - math.pi / 2) < 0.15, final
    delta = np.array([abs(e[1]["delta"][0]) for e in log])
    assert delta.max() <= 0.5 + 0.01, delta.max()
    assert delta.max() > 0.45  # the turn does press against the limit
    _within_bounds(problem, log)


@pytest.mark.parametrize(
    "q0",
    [[0.0, math.pi], [1.0, math.pi], [-0.5, -3.0]],
    ids=["acados_x0", "cart_offset", "other_side"],
)
def test_cartpole_swings_up_and_stays_up(q0: list[float]) -> None:
    shipped = load_problem(_path("cartpole"))
    problem = Problem.model_validate(
        {**shipped.model_dump(), "initial_state": {"q": q0, "dq": [0.0, 0.0]}}
    )
    seconds, hold = 4.0, 1.0
    log = _fly(problem, seconds)
    theta = np.array([e[1]["q"][1] for e in log])
    err = np.abs(np.arctan2(np.sin(theta), np.cos(theta)))  # distance to upright, mod 2 pi
    up = err < 0.1
    # the first time after which the pole never leaves |theta| < 0.1 again
    first = next((i for i in range(len(up)) if up[i:].all()), len(up))
    t_up = log[min(first, len(log) - 1)][0]
    print(f"cartpole {q0}: upright from t = {t_up:.2f} s")
    assert first < len(up) and t_up <= seconds - hold, t_up
    assert np.abs(np.array([e[2] for e in log[:-1]])).max() <= 80.0 + BOUND_TOL
    _within_bounds(problem, log)


def _stack(sol) -> tuple[np.ndarray, np.ndarray]:
    u = np.array([np.concatenate([np.ravel(v) for v in c.values()]) for c in sol.controls])
    x = np.array([np.concatenate([np.ravel(v) for v in s.values()]) for s in sol.states])
    return u, x


def test_quadrotor_expression_model_is_the_preset() -> None:
    """Given the preset's reference (its flat attitude and feed-forward, which only a preset
    derives), the written-out model's solutions equal circle.yaml's over closed-loop ticks."""
    preset = load_problem(_path("circle"))
    written = load_problem(_path("quadrotor_expression"))
    assert written.expression_model == preset.expression_model
    a, b = Solver(preset), Solver(written)
    b.reference = ReferenceTrajectory(preset)  # the flat reference and feed-forward controls
    mans = a.manifolds
    x = {c: mans[c].codec.decode(v) for c, v in preset.initial_state.items()}
    dt = preset.horizon.dt
    for i in range(8):
        t = i * dt
        wire = {c: mans[c].codec.encode(x[c]) for c in x}
        sa, sb = a.solve(wire, t), b.solve(wire, t)
        (ua, xa), (ub, xb) = _stack(sa), _stack(sb)
        assert sa.status == sb.status == "ok"
        np.testing.assert_allclose(ub, ua, rtol=0, atol=1e-9)
        np.testing.assert_allclose(xb, xa, rtol=0, atol=1e-9)
        assert sb.cost == pytest.approx(sa.cost, rel=1e-9, abs=1e-9)
        x = _plant_step(a.program, mans, x, ua[0], t, dt)


def test_quadrotor_expression_flies_the_circle_on_its_own_reference() -> None:
    """Without the preset's feed-forward the solutions differ (attitude target: the level path
    heading, not the tilted flat attitude at yaw 0; control target: hover thrust, zero rates),
    but the model still flies circle.yaml's circle past the ball."""
    problem = load_problem(_path("quadrotor_expression"))
    solver = Solver(problem)
    preset = Solver(load_problem(_path("circle")))
    state = {c: list(v) for c, v in problem.initial_state.items()}
    differ = np.abs(_stack(solver.solve(state, 0.0))[0] - _stack(preset.solve(state, 0.0))[0])
    assert differ.max() > 0.1  # the yaw target differs by pi/2 at the start
    solver.reset()
    ref = ReferenceTrajectory(problem)
    ball = problem.obstacles[0]
    log = _fly(problem, 8.4, solver)  # one lap
    errors = [np.linalg.norm(e[1]["p"] - ref.kinematics(e[0]).p) for e in log if e[0] >= 1.0]
    rmse = math.sqrt(float(np.mean(np.square(errors))))
    clearance = min(np.linalg.norm(e[1]["p"] - ball.center) for e in log) - ball.radius
    print(f"quadrotor_expression: rmse {rmse:.3f} m, clearance {clearance:.3f} m")
    assert rmse < 0.3 and clearance > 0.05, (rmse, clearance)
    _within_bounds(problem, log)
