"""The receding-horizon solver: Solution shape, input errors, statuses, closed-loop behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from bench.closed_loop import graphmpc_controller, hardened, run
from schemas.load import load_problem
from schemas.messages import ObstacleUpdate, Solution
from schemas.problem import Problem
from service import parameters
from service.errors import InputError
from service.graph import HeldStep
from service.manifolds import manifold
from service.solver import Solver
from service.wire import parse_state


def _variant(name: str, edit) -> Problem:
    data = yaml.safe_load(open(f"problems/{name}.yaml"))
    edit(data)
    return Problem.model_validate(data)


@pytest.fixture(scope="module")
def circle() -> Problem:
    return load_problem("problems/circle.yaml")


def test_solution_has_one_control_per_step_and_named_residuals(circle: Problem) -> None:
    sol = Solver(circle).solve(circle.initial_state, 0.0)
    N = circle.horizon.steps
    assert sol.status == "ok"
    assert len(sol.controls) == N and len(sol.states) == N + 1 and len(sol.reference) == N + 1
    assert set(sol.controls[0]) == {"omega", "thrust"}
    np.testing.assert_allclose(sol.states[0]["p"], circle.initial_state["p"], atol=1e-3)
    for k in range(N):
        assert f"dynamics[{k}]" in sol.residuals and f"vcbf[ball][{k}]" in sol.residuals
    assert "terminal" in sol.residuals and "initial" in sol.residuals
    # near hover at the start: thrust about m g
    assert sol.controls[0]["thrust"][0] == pytest.approx(9.81, abs=1.0)
    Solution.model_validate_json(sol.model_dump_json())  # round-trips through JSON


@pytest.mark.parametrize(
    ("state", "code", "path"),
    [
        (
            {"R": [1, 0, 0, 0], "p": [0, 0, 1], "v": [0, 0, 0], "q": [1]},
            "unknown_component",
            "state.q",
        ),
        ({"R": [1, 0, 0, 0], "p": [0, 0, 1]}, "invalid_request", "state.v"),
        ({"R": [1, 0, 0, 0], "p": [0, 0], "v": [0, 0, 0]}, "invalid_request", "state.p"),
        ({"R": [1, 1, 0, 0], "p": [0, 0, 1], "v": [0, 0, 0]}, "not_unit_quaternion", "state.R"),
    ],
)
def test_malformed_state_raises_input_error_naming_the_field(circle, state, code, path) -> None:
    with pytest.raises(InputError) as e:
        Solver(circle).solve(state, 0.0)
    assert (e.value.code, e.value.path) == (code, path)


def test_nan_state_gives_a_status_not_an_exception(circle: Problem) -> None:
    solver = Solver(circle)
    sol = solver.solve({"R": [1, 0, 0, 0], "p": [math.nan, 0, 1], "v": [0, 0, 0]}, 0.0)
    assert sol.status == "invalid_state" and sol.controls == []
    assert solver.solve(circle.initial_state, 0.0).status == "ok"  # still serves afterwards


def test_absurd_state_never_raises(circle: Problem) -> None:
    sol = Solver(circle).solve({"R": [0, 1, 0, 0], "p": [1e6, -1e6, 1e6], "v": [1e4, 0, 0]}, 0.0)
    assert sol.status in ("ok", "diverged", "constraint_violation")


def test_converge_mode_reaches_tolerance_and_lowers_cost(circle: Problem) -> None:
    rt = Solver(circle).solve(circle.initial_state, 0.0)
    conv = _variant("circle", lambda d: d.__setitem__("solver", {"mode": "converge"}))
    sol = Solver(conv).solve(conv.initial_state, 0.0)
    assert sol.status == "converged" and sol.iterations > rt.iterations
    # the model held tighter than the realtime tick's (whose defect buys it a hair of cost)
    assert sol.dynamics_defect <= 1e-6 and sol.dynamics_defect < rt.dynamics_defect
    assert sol.cost <= rt.cost * (1 + 1e-5)


def test_deadline_returns_best_iterate_with_status_deadline() -> None:
    p = _variant(
        "circle",
        lambda d: d.__setitem__(
            "solver", {"mode": "converge", "max_iterations": 50, "deadline_ms": 0.001}
        ),
    )
    sol = Solver(p).solve(p.initial_state, 0.0)
    assert sol.status == "deadline" and len(sol.controls) == p.horizon.steps


def test_levenberg_marquardt_solves_too() -> None:
    p = _variant(
        "circle",
        lambda d: d.__setitem__("solver", {"type": "levenberg_marquardt", "mode": "converge"}),
    )
    sol = Solver(p).solve(p.initial_state, 0.0)
    assert sol.status in ("converged", "max_iterations")
    gn = _variant("circle", lambda d: d.__setitem__("solver", {"mode": "converge"}))
    assert sol.cost == pytest.approx(Solver(gn).solve(gn.initial_state, 0.0).cost, rel=0.05)


def test_obstacle_update_moves_the_prediction_and_unknown_name_is_an_error(circle) -> None:
    solver = Solver(circle)
    solver.set_obstacles(
        [ObstacleUpdate(name="ball", position=[2.0, 0.5, 1.0], velocity=[0, 1, 0])]
    )
    sol = solver.solve(circle.initial_state, 0.0)
    ball = sol.obstacles[0]
    np.testing.assert_allclose(ball.positions[0], [2.0, 0.5, 1.0])
    np.testing.assert_allclose(ball.positions[10], [2.0, 0.5 + 10 * circle.horizon.dt, 1.0])
    # the ball now sits right ahead: the vCBF is active at the start of the horizon
    assert sol.residuals["vcbf[ball][0]"] > 0 or sol.states[5]["p"][0] < 1.99
    with pytest.raises(InputError) as e:
        solver.set_obstacles([ObstacleUpdate(name="wall", position=[0, 0, 0])])
    assert (e.value.code, e.value.path) == ("unknown_obstacle", "obstacles[0].name")


def test_closed_loop_circle_tracks_and_avoids_the_ball(circle: Problem) -> None:
    result = run(circle, graphmpc_controller(circle), "graphmpc", 160).summary()
    assert result["failed_ticks"] == 0
    assert result["tracking_rmse_m"] < 0.3
    assert result["min_clearance_m"] > 0.1  # never inside the ball (radius 0.3)


def test_closed_loop_without_obstacle_factor_would_collide(circle: Problem) -> None:
    """The ball sits on the path: only the CBF keeps the vehicle out of it."""
    p = _variant("circle", lambda d: d.__setitem__("factors", d["factors"][:6]))
    # it enters the ball around tick 40, deepest by tick 60 (-0.29 m, as over the whole lap)
    result = run(p, graphmpc_controller(p), "graphmpc", 60).summary()
    assert result["min_clearance_m"] < 0.0


def test_hover_converges_to_the_target() -> None:
    p = load_problem("problems/hover.yaml")
    solver = Solver(p)
    from service.sim.plant import make_plant

    plant = make_plant(p)
    for i in range(100):
        sol = solver.solve(plant.state(), i * p.horizon.dt)
        u = sol.controls[0]
        plant.step(u["omega"], u["thrust"][0], p.horizon.dt)
    assert np.linalg.norm(np.asarray(plant.p) - np.array(p.reference.position)) < 0.05


def test_attitude_slew_through_pitch_90_on_so3() -> None:
    """A 170° slew through pitch 90° (gimbal lock for ZYX Euler angles) converges on SO(3)."""
    p = load_problem("problems/attitude.yaml")
    result = run(p, graphmpc_controller(p), "graphmpc", 90)
    final_error = result.tracking_errors[-1]
    assert final_error < 0.1  # rad from the final keyframe
    # the largest pitch (ZYX) the body passed through on the way, in that same run
    so3 = manifold("SO3")
    max_pitch = 0.0
    for entry in result.trajectory:
        R = np.asarray(so3.codec.decode(entry["state"]["R"]))
        max_pitch = max(max_pitch, abs(math.degrees(math.asin(max(-1.0, min(1.0, -R[2, 0]))))))
    assert max_pitch > 80.0


@pytest.mark.slow
def test_static_obstacle_alpha_sweep_smaller_alpha_keeps_more_distance() -> None:
    """Paper Fig. 5: as alpha decreases the vehicle keeps a larger minimum distance."""
    clearances = []
    for alpha in (0.3, 1.2):
        p = _variant("static_obstacle", lambda d, a=alpha: d["factors"][6].__setitem__("alpha", a))
        clearances.append(run(p, graphmpc_controller(p), "g", 160).summary()["min_clearance_m"])
    assert clearances[0] > clearances[1] > 0.0


def test_moving_obstacle_vcbf_avoids_the_ball() -> None:
    p = load_problem("problems/moving_obstacle.yaml")
    # the closest approach is at tick ~114 (0.22 m); later ticks come no closer
    result = run(p, graphmpc_controller(p), "g", 140).summary()
    assert result["failed_ticks"] == 0 and result["min_clearance_m"] > 0.0


def test_near_singular_system_takes_a_damped_step_and_the_next_solve_is_fine(circle) -> None:
    """A huge vertical speed makes the Gauss-Newton system indeterminate (found by fuzzing)."""
    solver = Solver(circle)
    wild = solver.solve({"R": [1, 0, 0, 0], "p": [2, 0, 1], "v": [0, 1.5, -1e6]}, 0.0)
    # the plan cannot follow the model from there in one tick: it says so
    assert wild.status in ("ok", "diverged", "constraint_violation")
    # the tick after shifts a plan 1e6 m/s away: it may not reach the model in its two
    # iterations (and says so), the one after does
    statuses = [solver.solve(circle.initial_state, 0.05 * k).status for k in (1, 2)]
    assert statuses[0] in ("ok", "constraint_violation") and statuses[1] == "ok"


def test_a_singular_feedback_step_is_a_diverged_answer_not_an_exception(
    circle, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A prepared tick whose feedback step and its damped fallback both meet a singular stage
    (injected: found with hard bounds and Levenberg-Marquardt) answers `diverged`, and the
    solver goes on: the next plain tick is fine."""
    a, _, state, t = _twins(circle, ticks=2)
    assert a.prepare(t)
    riccati = a._optimizer.riccati

    def singular(*_args, **_kw):
        raise RuntimeError("the Riccati recursion met a singular stage")

    monkeypatch.setattr(riccati, "forward", singular)
    sol = a.solve(state, t)
    assert sol.status == "diverged" and "singular stage" in sol.message
    monkeypatch.undo()
    assert a.solve(state, t + circle.horizon.dt).status in ("ok", "constraint_violation")


def test_reference_override_in_wire_form_gives_the_same_plan() -> None:
    problem = load_problem("problems/circle.yaml")
    x0 = {c: list(v) for c, v in problem.initial_state.items()}
    plain = Solver(problem).solve(x0, 0.0)
    override = Solver(problem).solve(x0, 0.0, reference=plain.reference)
    assert override.status == plain.status
    a = np.array([x for u in plain.controls for v in u.values() for x in v])
    b = np.array([x for u in override.controls for v in u.values() for x in v])
    assert np.max(np.abs(a - b)) < 1e-6


# ------------------------------------------------------- real-time iteration: prepare(t)
def _plan(sol: Solution) -> np.ndarray:
    return np.array([np.concatenate([u[c] for c in sorted(u)]) for u in sol.controls])


def _twins(problem: Problem, ticks: int = 3) -> tuple[Solver, Solver, dict, float]:
    """Two solvers with the same history (each tick flies to its own plan's x_1): the state
    and time of the next tick."""
    a, b = Solver(problem), Solver(problem)
    dt, state = problem.horizon.dt, dict(problem.initial_state)
    for i in range(ticks):
        sol_a, sol_b = a.solve(state, i * dt), b.solve(state, i * dt)
        np.testing.assert_array_equal(_plan(sol_a), _plan(sol_b))
        state = sol_a.states[1]
    return a, b, state, ticks * dt


@pytest.mark.parametrize("name", ["circle", "multi_obstacle", "rover"])
def test_a_prepared_solve_is_the_plain_solve_when_the_state_is_the_prediction(name) -> None:
    """prepare(t) linearises at the shifted warm start with x_0 at its prediction and
    eliminates down to x_0; when the measured state is that prediction, the feedback step is
    the plain solve's step, so the plans agree (to rounding), hard multipliers included."""
    problem = load_problem(f"problems/{name}.yaml")
    if name == "multi_obstacle":
        problem = hardened(problem, 0.5)
    a, b, state, t = _twins(problem)
    assert a.prepare(t)
    sol_a, sol_b = a.solve(state, t), b.solve(state, t)
    assert sol_a.status == sol_b.status and sol_a.iterations == sol_b.iterations
    np.testing.assert_allclose(_plan(sol_a), _plan(sol_b), atol=1e-6)


def test_the_preparation_makes_every_iteration_but_the_last_at_the_predicted_state(circle):
    """Advanced-step RTI: a realtime tick of n iterations makes n - 1 in its preparation, so
    the feedback phase is one step (and its line search); the tick still reports n."""
    a, _, state, t = _twins(circle)
    assert a.prepare(t)
    assert a._optimizer.rti.prepared.done == circle.solver.iterations - 1 == 1
    sol = a.solve(state, t)
    assert sol.status == "ok" and sol.iterations == circle.solver.iterations
    assert a.timings["linearize"] == 0.0  # the feedback phase linearised nothing


def test_a_prepared_converge_solve_reaches_the_plain_solves_optimum() -> None:
    """Converge mode: the preparation iterates to convergence at the predicted x_0, the
    feedback phase goes on from there with the measured one; with the state at the
    prediction both reach the same optimum (cost within the relative tolerance)."""
    problem = load_problem("problems/cartpole.yaml")
    a, b, state, t = _twins(problem)
    assert a.prepare(t)
    assert a._optimizer.rti.prepared.done >= 1
    sol_a, sol_b = a.solve(state, t), b.solve(state, t)
    assert sol_a.status == sol_b.status == "converged"
    tolerance = problem.solver.relative_tolerance
    assert abs(sol_a.cost - sol_b.cost) <= 10 * tolerance * sol_b.cost


def test_the_feedback_step_is_the_gauss_newton_step_at_the_prepared_point(circle) -> None:
    """With a measured x_0 away from the prediction, the feedback phase's step (the x_0 prior
    at its new target added to the prepared elimination) is the step of the whole graph
    linearised at the prepared point with that target."""
    a, _, state, t = _twins(circle)
    assert a.prepare(t)
    opt, compiled = a._optimizer, a.compiled
    moved = {**state, "p": list(np.add(state["p"], [0.03, -0.02, 0.01]))}
    parameters.set_targets(a.program, a.manifolds, parse_state(circle, moved), None, None)
    values = opt.rti.prepared.values
    _, held, _ = opt.rti.feedback(opt)
    step = held.flat() if isinstance(held, HeldStep) else held
    a.program.evaluate()  # the kernel still holds the prepared point: now with the prior
    # the chain solver's iterates are kernel points: gtsam's Values of the same point
    gvalues = compiled.values_from(values.columns, values.controls)
    with compiled.kernel_rows():  # the kernel's rows, at the point it holds (gvalues)
        full = compiled.graph.linearize(gvalues).eliminateSequential(opt._ordering).optimize()
    full_flat = full.vector(compiled.delta_keys)
    p_at = list(circle.state).index("p")
    dims = [m.dim for m in compiled.manifolds.values()]
    start = sum(dims[:p_at]) * (circle.horizon.steps + 1)
    assert np.abs(step[start : start + 3]).max() > 0.01  # the step carries the new x_0
    np.testing.assert_allclose(step, full_flat, atol=1e-8)


def test_a_prepared_solve_with_a_measured_state_tracks_as_the_plain_one(circle) -> None:
    """In closed loop against the RKMK4 plant (x_0 is not the prediction), preparing every
    next tick keeps the tracking and the clearance of the plain solve."""
    plain = run(circle, graphmpc_controller(circle), "plain", 120).summary(False)
    prepared = run(circle, graphmpc_controller(circle, prepare=True), "rti", 120).summary(False)
    assert prepared["failed_ticks"] == 0 and "prepare_ms" in prepared
    assert prepared["tracking_rmse_m"] <= 1.1 * plain["tracking_rmse_m"]
    assert prepared["min_clearance_m"] >= plain["min_clearance_m"] - 0.02


def test_a_solve_the_preparation_does_not_fit_discards_it() -> None:
    """Another time, an obstacle update or a reference override: the solve is the plain one
    (the hard multipliers' shift of the preparation undone)."""
    problem = hardened(load_problem("problems/multi_obstacle.yaml"), 0.5)
    dt = problem.horizon.dt
    a, b, state, t = _twins(problem)
    for s in (a, b):  # nonzero multipliers and penalties: a shift moves them
        rng = np.random.default_rng(1)
        for f in s.multipliers.families:
            f.lam[...] = rng.uniform(0.0, 60.0, f.lam.shape)  # mu up to 15: rows active
            f.s[...] = rng.uniform(1.0, 3.0, f.s.shape)
        s.multipliers.write()
    assert a.prepare(t)
    np.testing.assert_allclose(_plan(a.solve(state, t + dt)), _plan(b.solve(state, t + dt)))
    assert a.prepare(t + 2 * dt)
    update = [ObstacleUpdate(name="s1", position=[-2.0, -1.2, 1.1])]
    a.set_obstacles(update)
    b.set_obstacles(update)
    np.testing.assert_allclose(_plan(a.solve(state, t + 2 * dt)), _plan(b.solve(state, t + 2 * dt)))


def test_prepare_needs_a_warm_start() -> None:
    circle = load_problem("problems/circle.yaml")
    solver = Solver(circle)
    assert not solver.prepare(0.05)  # nothing to shift yet
    solver.solve(circle.initial_state, 0.0)
    assert not solver.prepare(0.05 + 100 * circle.horizon.dt)  # beyond the horizon
    assert solver.prepare(0.05)


@pytest.mark.parametrize("mode", ["realtime", "converge"])
def test_levenberg_marquardt_prepares_too(mode: str) -> None:
    """Levenberg-Marquardt's preparation eliminates the system damped as its next step is:
    with the state at the prediction, the prepared realtime tick is the plain one, and the
    prepared converge solve reaches the plain one's optimum (one feedback step after it)."""
    lm = _variant(
        "circle", lambda d: d.__setitem__("solver", {"type": "levenberg_marquardt", "mode": mode})
    )
    a, b, state, t = _twins(lm)
    assert a.prepare(t)
    sol_a, sol_b = a.solve(state, t), b.solve(state, t)
    assert sol_a.status == sol_b.status
    if mode == "converge":
        tolerance = lm.solver.relative_tolerance
        assert abs(sol_a.cost - sol_b.cost) <= 10 * tolerance * sol_b.cost
        return
    assert sol_a.iterations == sol_b.iterations and a.timings["linearize"] == 0.0
    np.testing.assert_allclose(_plan(sol_a), _plan(sol_b), atol=1e-6)


def test_a_discarded_levenberg_marquardt_preparation_leaves_the_plain_solve() -> None:
    """The preparation's iterations move the damping; a solve it does not fit (another time)
    starts from the damping a plain solve would have, so it is the plain solve."""
    lm = _variant("circle", lambda d: d["solver"].__setitem__("type", "levenberg_marquardt"))
    a, b, state, t = _twins(lm, ticks=30)  # past the ball: the damping has risen and falls
    assert a.prepare(t)
    later = t + lm.horizon.dt
    np.testing.assert_array_equal(_plan(a.solve(state, later)), _plan(b.solve(state, later)))


def test_a_realtime_levenberg_marquardt_tick_retries_a_rejected_step() -> None:
    """A rejected trial raises the damping and is tried again within its iteration instead of
    spending one, so near the obstacle a realtime tick keeps more of its accepted steps (each
    rejection used to cost an iteration: 0.187 m of tracking against Gauss-Newton's 0.141)."""
    lm = _variant("circle", lambda d: d["solver"].__setitem__("type", "levenberg_marquardt"))
    solver = Solver(lm)
    state, dt = dict(lm.initial_state), lm.horizon.dt
    steps = iterations = rejected = 0
    for i in range(40):  # the ball is met around tick 17
        sol = solver.solve(state, i * dt)
        assert sol.status in ("ok", "constraint_violation")
        # its iterations, and constraint iterations while the plan is off its model
        assert sol.iterations >= lm.solver.iterations
        state = sol.states[1]
        steps += solver._optimizer.rule.steps
        rejected += solver._optimizer.rule.rejected
        iterations += sol.iterations
    assert rejected > 0  # the scenario does reject steps
    assert steps > iterations - rejected
