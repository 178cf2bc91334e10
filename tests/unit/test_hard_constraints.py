"""Hard constraints (`hard: true`, the augmented Lagrangian of service/augmented_lagrangian.py):
the multiplier update reaches the KKT multiplier where soft mode bends the constraint, hard rows'
Jacobians match central differences, multipliers shift with the warm start, the Solution reports
every hard constraint, and the closed loop keeps a barrier's margin at a sigma where soft mode
cuts into it. Also the solver's own input checks of issue 11 (t, non-finite plans)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

from bench.closed_loop import graphmpc_controller, hardened, run, with_barrier_sigma
from schemas.load import load_problem
from schemas.messages import Solution
from schemas.problem import Problem
from service.errors import InputError
from service.solver import Solver
from tests.unit.jacobian_harness import Report, check_jacobians
from tests.unit.test_factor_jacobians import TOL, sample, unicycle

HARD_KINDS = ("control_bounds", "cbf", "geofence", "expression", "inequality", "barrier")


def toy(hard: bool = True, equality: bool = False, **solver) -> Problem:
    """u_k wants 2 (control reference, sigma 1) but u <= 1 (or, `equality`, u - 0.5 = 0): the
    KKT multiplier of the active row is 1 (1.5 for the equality), whatever the penalty (rho_0 =
    1 / window² = 100 whatever the constraint's sigma 0.5, so an update that forgets rho misses
    it)."""
    factors: list[dict] = [
        {"type": "dynamics", "sigma": {"x": 0.01}},
        {"type": "control_reference", "sigma": 1.0},
    ]
    if equality:
        factors.append(
            {"type": "expression", "name": "hold", "residual": "u - 0.5", "sigma": 0.5}
            | {"hard": hard}
        )
    else:
        factors.append({"type": "control_bounds", "sigma": 0.5, "hard": hard})
    return Problem.model_validate(
        {
            "name": "toy",
            "model": {"type": "expression", "dynamics": {"x": "u"}, "integrator": "euler"},
            "state": {"x": "R1"},
            "controls": {"u": {"dim": 1, "min": [-1.0], "max": [1.0], "reference": [2.0]}},
            "horizon": {"steps": 4, "dt": 0.1},
            "reference": {"type": "setpoint", "state": {"x": [0.0]}},
            "initial_state": {"x": [0.0]},
            "factors": factors,
            # a fixed penalty (growth 1): only the multiplier update can remove the violation
            "solver": {"mode": "converge", "max_iterations": 60, "penalty_growth": 1.0} | solver,
        }
    )


def controls(sol: Solution) -> np.ndarray:
    return np.array([c["u"][0] for c in sol.controls])


# ---------------------------------------------------------------------------------- schema
@pytest.mark.parametrize("kind", HARD_KINDS)
def test_hard_is_accepted_on_constraint_factors(kind: str) -> None:
    data = unicycle("euler")
    spec = next(f for f in data["factors"] if f["type"] == kind)
    spec["hard"] = True
    Problem.model_validate(data)


@pytest.mark.parametrize("kind", ["dynamics", "reference", "control_rate"])
def test_hard_is_refused_where_it_means_nothing(kind: str) -> None:
    data = unicycle("euler")
    next(f for f in data["factors"] if f["type"] == kind)["hard"] = True
    with pytest.raises(ValidationError, match="hard"):
        Problem.model_validate(data)


# -------------------------------------------------------------------------- the update rule
def test_multiplier_update_reaches_the_kkt_multiplier_where_soft_mode_bends() -> None:
    soft = Solver(toy(hard=False)).solve({"x": [0.0]})
    # the soft hinge with sigma 0.5 settles at u = 1.2, 0.2 beyond the bound
    np.testing.assert_allclose(controls(soft), 1.2, atol=1e-6)
    solver = Solver(toy())
    sol = solver.solve({"x": [0.0]})
    tol = solver.problem.solver.constraint_tolerance
    assert sol.status == "converged", sol.message
    assert np.all(controls(sol) <= 1.0 + tol), controls(sol)
    assert [c.name for c in sol.constraints] == [f"control_bounds[{k}]" for k in range(4)]
    for c in sol.constraints:
        assert c.kind == "control_bounds" and c.violation <= tol
        assert c.multiplier == pytest.approx(1.0, abs=5e-3)  # the KKT multiplier of u <= 1
    # the named residual of a hard row is its whitened violation, not its shifted AL row
    assert all(sol.residuals[c.name] <= tol for c in sol.constraints)


def test_equality_multiplier_is_the_kkt_multiplier() -> None:
    solver = Solver(toy(equality=True))
    sol = solver.solve({"x": [0.0]})
    tol = solver.problem.solver.constraint_tolerance
    np.testing.assert_allclose(controls(sol), 0.5, atol=tol)
    assert all(c.kind == "expression" and c.violation <= tol for c in sol.constraints)
    assert all(c.multiplier == pytest.approx(1.5, abs=5e-3) for c in sol.constraints)


def test_one_update_is_lambda_plus_rho_g_and_the_penalty_grows_when_stuck() -> None:
    """At u = 1.05 (g = 0.05, within the window 0.1; rho_0 = 1 / 0.1² = 100 whatever the
    sigma): lambda 0 -> 5 -> 10 at the same point, mu = lambda / rho in the kernel's
    parameters; the second time the violation has not shrunk, so (growth 100) rho grows
    100-fold after that update."""
    solver = Solver(toy(penalty_growth=100.0))
    compiled, al = solver.compiled, solver.multipliers
    (fam,) = al.families
    assert al.window == 0.1
    s0 = 0.5 * math.sqrt(100.0)  # s = sigma sqrt(rho): the kernel's whitening 1/sigma cancels
    columns = [np.zeros((1, 5))]
    u = np.full((1, 4), 1.05)
    compiled.prepare_columns(columns, u)
    al.update(compiled.program.residual)
    np.testing.assert_allclose(fam.violation[0], 0.05)  # the upper row, every step
    np.testing.assert_allclose(fam.violation[1], 0.0)  # u >= -1 holds
    np.testing.assert_allclose(fam.lam[0], 5.0)  # max(0, 0 + 100 * 0.05)
    np.testing.assert_allclose(fam.lam[1], 0.0)
    np.testing.assert_allclose(fam.s, s0)  # a first measure: nothing to compare with
    np.testing.assert_allclose(fam.mu[0], 0.05)  # mu = lambda / rho, in the kernel
    compiled.prepare_columns(columns, u)  # the same point under the new lambda
    al.update(compiled.program.residual)
    np.testing.assert_allclose(fam.violation[0], 0.05)  # measured back out of the shifted row
    np.testing.assert_allclose(fam.lam[0], 10.0)  # lambda + rho g with the old rho
    np.testing.assert_allclose(fam.s[0] ** 2, 100.0 * s0**2)  # stuck: rho grew
    np.testing.assert_allclose(fam.mu[0], 10.0 / 1e4)
    np.testing.assert_allclose(fam.s[1], s0)  # the inactive side keeps rho_0


def test_a_row_beyond_the_window_keeps_its_multiplier() -> None:
    """At u = 1.5 (g = 0.5, beyond the window 0.1) rho g is no multiplier estimate (the point
    is far from the subproblem's solution): lambda stays where it was, and rho still grows
    where the violation does not shrink."""
    solver = Solver(toy(penalty_growth=100.0))
    compiled, al = solver.compiled, solver.multipliers
    (fam,) = al.families
    fam.lam[0] = 0.7
    al.write()
    columns = [np.zeros((1, 5))]
    u = np.full((1, 4), 1.5)
    for _ in range(2):
        compiled.prepare_columns(columns, u)
        al.update(compiled.program.residual)
        np.testing.assert_allclose(fam.violation[0], 0.5)
        np.testing.assert_allclose(fam.lam[0], 0.7)
    np.testing.assert_allclose(fam.s[0] ** 2, 100.0 * fam.s0[0, 0] ** 2)


@pytest.mark.parametrize("optimizer", ["gauss_newton", "levenberg_marquardt"])
@pytest.mark.parametrize("mode", ["realtime", "converge"])
def test_both_optimizers_in_both_modes_meet_the_hard_bound(optimizer: str, mode: str) -> None:
    """Realtime: one iteration a tick plus the extra ones while the bound is violated."""
    solver = Solver(toy(type=optimizer, mode=mode, iterations=1))
    for k in range(3):  # the multipliers carry over from tick to tick
        sol = solver.solve({"x": [0.0]}, 0.1 * k)
    tol = solver.problem.solver.constraint_tolerance
    assert sol.status in ("ok", "converged"), sol.message
    assert max(c.violation for c in sol.constraints) <= tol
    assert all(c.multiplier == pytest.approx(1.0, abs=5e-3) for c in sol.constraints)


def test_without_the_iteration_budget_the_status_says_constraint_violation() -> None:
    p = toy(mode="realtime", iterations=1, constraint_iterations=0)
    sol = Solver(p).solve({"x": [0.0]})
    assert sol.status == "constraint_violation"
    assert "control_bounds[0]" in sol.message


def test_multipliers_shift_with_the_warm_start() -> None:
    solver = Solver(toy())
    al = solver.multipliers
    (fam,) = al.families
    fam.lam[...] = np.arange(8.0).reshape(2, 4)
    al.shift(1)
    np.testing.assert_allclose(fam.lam, [[1, 2, 3, 3], [5, 6, 7, 7]])
    np.testing.assert_allclose(fam.mu, fam.lam / 100.0)  # rho = rho_0 = 100
    # a solve one step on shifts them; a cold start (reset) zeroes them
    solver.solve({"x": [0.0]}, 0.0)
    before = fam.lam.copy()
    solver.solve({"x": [0.1]}, 0.1)
    assert solver._shift == 1 and np.all(fam.lam[0] > 0.9) and before[0, 1] > 0.9
    solver.reset()
    solver.solve({"x": [0.0]}, 5.0)
    assert solver._shift is None


# ---------------------------------------------------------------------------- the catalogue
def test_catalogue_and_families_say_which_factors_are_hard() -> None:
    solver = Solver(hardened(load_problem("problems/static_obstacle.yaml")))
    hard = {f.kind for f in solver.compiled.catalogue if f.hard}
    assert hard == {"control_bounds", "cbf"}
    assert {f.kind for f in solver.program.families if f.hard} == hard
    sol = solver.solve(dict(solver.problem.initial_state), 0.0)
    names = {c.name for c in sol.constraints}
    assert names == {f.name for f in solver.compiled.catalogue if f.hard}
    assert names <= set(sol.residuals)


# ---------------------------------------------------------------------------- Jacobians
def unicycle_hard(lookahead: float) -> dict:
    """The harness's unicycle case with every constraint factor hard."""
    data = unicycle("rk4")
    data["name"] = "unicycle_hard"
    for f in data["factors"]:
        if f["type"] in HARD_KINDS:
            f["hard"] = True
    data.setdefault("solver", {})["constraint_lookahead"] = lookahead
    return data


def test_lookahead_linearises_rows_near_their_boundary_as_active() -> None:
    """constraint_lookahead eps: an inactive hard inequality row with -eps < g + mu <= 0 keeps
    residual 0 but gets the Jacobian it would have if active (the same row evaluated with mu
    moved up by eps, where it is), a row further inside gets none, and an active row the
    plain AL row's; equalities are untouched."""
    eps = 0.3
    solver = Solver(Problem.model_validate(unicycle_hard(lookahead=eps)))
    prog, al = solver.program, solver.multipliers
    solver.solve(dict(solver.problem.initial_state), 0.0)  # the kernel's columns: a solution
    rng = np.random.default_rng(5)
    for f in al.families:
        f.s[...] = rng.uniform(1.0, 3.0, f.s.shape)
        f.lam[...] = rng.uniform(0.0, 0.5, f.lam.shape) * f.s**2 / f.sigma**2
    al.write()

    def evaluate() -> tuple[np.ndarray, dict]:
        prog.evaluate()
        return prog.residual.copy(), {v: J.copy() for v, J in prog.jacobian.items()}

    r0, J0 = evaluate()
    for f in al.families:  # g + mu, per row and step
        f.mu[...] += 1e3
    big, _ = evaluate()
    shifted = {id(f): big[f.rows, f.steps] * f.sigma / f.scale - 1e3 for f in al.families}
    for f in al.families:
        f.mu[...] += eps - 1e3
    _, J_up = evaluate()
    counts = {"band": 0, "inside": 0, "active": 0}
    for f in al.families:
        if f.equality:
            continue
        x = shifted[id(f)]
        for v, J in J0.items():
            d = J.shape[1] // (prog.N + 1)
            for j, k in enumerate(range(f.steps.start, f.steps.stop)):
                for i, row in enumerate(range(f.rows.start, f.rows.stop)):
                    block, up = J[row, k * d : (k + 1) * d], J_up[v][row, k * d : (k + 1) * d]
                    if x[i, j] > 1e-9:
                        counts["active"] += 1
                        assert r0[row, k] > 0
                    elif x[i, j] > -eps + 1e-9:
                        counts["band"] += 1
                        assert r0[row, k] == 0.0
                        np.testing.assert_allclose(block, up, atol=1e-9)
                    elif x[i, j] < -eps - 1e-9:
                        counts["inside"] += 1
                        assert not block.any()
    assert min(counts.values()) > 0, counts


@pytest.mark.slow
def test_lookahead_saves_the_iterations_a_step_across_unseen_rows_costs() -> None:
    """multi_obstacle, every barrier hard at sigma 0.5 (issue 10's closed loop): with the
    plain hinge (lookahead 0) a tick's first Gauss-Newton step crosses rows that sat just inside
    their boundary and the extra iterations pull it back; linearising those rows as active
    saves most of them, and the barrier still holds to the tolerance."""
    base = hardened(load_problem("problems/multi_obstacle.yaml"), 0.5)
    ticks, iterations = 80, {}
    for eps in (0.0, 0.1):
        data = base.model_dump(mode="json", exclude_unset=True)
        data["solver"]["constraint_lookahead"] = eps
        problem = Problem.model_validate(data)
        result = run(problem, graphmpc_controller(problem), f"eps={eps}", ticks)
        iterations[eps] = float(np.mean([t.iterations for t in result.ticks]))
        summary = result.summary(trajectory=False)
        if eps > 0:  # the plain hinge may run out of constraint iterations on the model's plan
            tolerance = problem.solver.constraint_tolerance
            assert summary["max_first_step_barrier_violation"] <= tolerance
        assert summary["failed_ticks"] == 0
    assert iterations[0.1] < 0.75 * iterations[0.0], iterations


def test_hard_rows_match_central_differences() -> None:
    """Every constraint factor of the unicycle case hard, with nonzero multipliers and grown
    penalties in the kernel's parameters: the harness checks the AL rows' Jacobians."""
    import tests.unit.test_factor_jacobians as tj

    # the AL rows' own derivative: without the lookahead's gated linearisation (tested below)
    data = unicycle_hard(lookahead=0.0)
    tj.CASES["unicycle_hard"] = lambda: data
    tj.solver.cache_clear()
    try:
        solver = tj.solver("unicycle_hard")
        al = solver.multipliers
        assert {f.kind for f in al.families} == set(HARD_KINDS)
        rng = np.random.default_rng(3)
        report = Report()
        for seed in range(3):
            values = sample("unicycle_hard", seed)
            for f in al.families:  # s >= 1, mu = lambda / rho in [0, 0.5] constraint units
                f.s[...] = rng.uniform(1.0, 3.0, f.s.shape)
                f.lam[...] = rng.uniform(0.0, 0.5, f.lam.shape) * f.s**2 / f.sigma**2
            al.write()
            check_jacobians(solver.compiled, values, report, TOL)
        assert not report.failures, "; ".join(report.failures[:10])
        for kind in ("control_bounds", "cbf", "geofence", "inequality", "barrier"):
            assert report.active_rows.get(kind, 0) >= 3, (kind, report.active_rows)
    finally:
        del tj.CASES["unicycle_hard"]
        tj.solver.cache_clear()


# ---------------------------------------------------------------------------- closed loop
@pytest.mark.slow  # tests/system/test_flyable_plans.py keeps the margin at the vehicle
def test_closed_loop_hard_barrier_keeps_the_margin_where_soft_cuts_into_it() -> None:
    """static_obstacle with the CBF's sigma at 0.5 (issue 10): soft mode cuts ~0.18 m into its
    0.2 m margin; hard mode keeps the margin (minus 0.05 m) and its first-step barrier condition
    to the tolerance, and no plan's control leaves its bounds."""
    problem = with_barrier_sigma(load_problem("problems/static_obstacle.yaml"), 0.5)
    margin = problem.factor("cbf").margin
    ticks = 110  # past the pillar at x = 0 (1 m/s from x = -4)
    soft = run(problem, graphmpc_controller(problem), "soft", ticks).summary(trajectory=False)
    hard_problem = hardened(problem)
    tol = hard_problem.solver.constraint_tolerance
    hard = run(hard_problem, graphmpc_controller(hard_problem), "hard", ticks).summary(False)
    assert soft["min_clearance_m"] < margin - 0.1, soft["min_clearance_m"]
    assert soft["max_first_step_barrier_violation"] > 10 * tol
    assert hard["min_clearance_m"] >= margin - 0.05, hard["min_clearance_m"]
    assert hard["max_first_step_barrier_violation"] <= tol
    assert hard["max_control_bound_violation"] <= tol
    assert hard["failed_ticks"] == 0


# ------------------------------------------------------------------ issue 11, items 3 and 4
@pytest.mark.parametrize("t", [1e308, -1e308, 1e10, math.inf, math.nan])
def test_a_time_no_clock_gives_is_an_input_error_naming_t(t: float) -> None:
    problem = load_problem("problems/circle.yaml")
    solver = Solver(problem)
    state = dict(problem.initial_state)
    solver.solve(state, 0.0)
    with pytest.raises(InputError) as e:
        solver.solve(state, t)
    assert e.value.path == "t" and e.value.code == "invalid_request"
    assert solver.solve(state, 0.05).status in ("ok", "converged")  # still serving


def test_a_plan_past_float_range_validates_against_its_own_schema() -> None:
    problem = load_problem("problems/circle.yaml")
    solver = Solver(problem)
    state = dict(problem.initial_state)
    solver.solve(state, 0.0)
    sol = solver.solve({**state, "p": [1e300, 0.0, 1.0]}, 0.05)
    assert sol.status == "diverged"
    wire = json.loads(sol.model_dump_json())
    Solution.model_validate(wire)  # every number a number: no null where the schema says one

    def finite(o: object) -> bool:
        if isinstance(o, float):
            return math.isfinite(o)
        if isinstance(o, dict):
            return all(finite(v) for v in o.values())
        if isinstance(o, list):
            return all(finite(v) for v in o)
        return True

    assert finite(wire)
    assert solver.solve(state, 0.1).status in ("ok", "converged")


def test_a_plan_past_float_range_carries_no_non_finite_number() -> None:
    """exp(1000) overflows the rollout: the Solution is `diverged` with no controls or states
    rather than infinities (null on the wire)."""
    problem = Problem.model_validate(
        {
            "name": "blowup",
            "model": {"type": "expression", "dynamics": {"x": "exp(u)"}, "integrator": "euler"},
            "state": {"x": "R1"},
            "controls": {"u": {"dim": 1, "reference": [1000.0]}},
            "horizon": {"steps": 4, "dt": 0.1},
            "reference": {"type": "setpoint", "state": {"x": [0.0]}},
            "initial_state": {"x": [0.0]},
            "factors": [
                {"type": "dynamics", "sigma": {"x": 0.01}},
                {"type": "control_reference", "sigma": 1.0},
            ],
        }
    )
    sol = Solver(problem).solve({"x": [0.0]})
    assert sol.status == "diverged" and sol.controls == [] and sol.states == []
    assert "float range" in sol.message
    Solution.model_validate(json.loads(sol.model_dump_json()))
