"""`hard: true` does not depend on the sigma it is written with (issue 27): acados' pendulum on a
cart (problems/pendulum_on_cart.yaml) with its |F| <= 80 N bound hard, in closed loop against the
plant in realtime mode (one Gauss-Newton iteration a tick, with and without the prepared tick),
swings up within 2 s at sigma 1e-3, 1e-2 and 1 with no diverged tick, and the three flights are
the same flight; in converge mode a cold solve meets the hard bound to its tolerance, with the
same multipliers at every sigma. Before the fix, sigma 1e-3 spun the pole (6-7 diverged ticks in
60), 1e-2 and 1 diverged on 47-58 of them (`python -m bench.hard_sigma`). Closed-loop figures
only; no timing is asserted."""

from __future__ import annotations

import numpy as np
import pytest

from bench.closed_loop import graphmpc_controller, run
from bench.hard_sigma import SIGMAS, hard_bounds, swing_up_time
from schemas.load import load_problem
from schemas.problem import Problem
from service.solver import Solver

TICKS = 45  # 2.25 s: up by 2 s, and still up at the end
SWING_UP_S = 2.0


def _problem(sigma: float, mode: str = "realtime") -> Problem:
    return hard_bounds(load_problem("problems/pendulum_on_cart.yaml"), sigma, mode)


@pytest.mark.parametrize("prepare", [False, True], ids=["plain", "prepared"])
def test_hard_bounds_swing_the_pendulum_up_whatever_their_sigma(prepare: bool) -> None:
    flights = []
    for sigma in SIGMAS:
        problem = _problem(sigma)
        assert problem.factor("control_bounds").hard
        result = run(problem, graphmpc_controller(problem, prepare=prepare), "hard", TICKS)
        statuses = [t.status for t in result.ticks]
        assert "diverged" not in statuses, (sigma, statuses)
        assert result.failures == 0, sigma
        up = swing_up_time(result.trajectory)
        assert up is not None and up <= SWING_UP_S, (sigma, up)
        # every plan's control within its box (hard bounds are projected; docs/constraints.md)
        summary = result.summary(trajectory=False)
        assert summary["max_control_bound_violation"] == 0.0
        states = [e["state"] for e in result.trajectory]
        flights.append(np.array([np.concatenate([x["q"], x["dq"]]) for x in states]))
    # the same flight at every sigma (measured: 2.5e-13 apart, rounding)
    for other in flights[1:]:
        np.testing.assert_allclose(other, flights[0], atol=1e-8)


def test_converge_mode_meets_hard_bounds_to_their_tolerance_whatever_their_sigma() -> None:
    """A cold solve from hanging down (the pendulum's swing-up: 37 iterations at every sigma,
    measured) converges with every bound met, and the multipliers do not see the sigma."""
    multipliers = []
    for sigma in SIGMAS:
        problem = _problem(sigma, "converge")
        data = problem.model_dump(mode="json", exclude_unset=True)
        data["solver"]["max_iterations"] = 80
        solver = Solver(Problem.model_validate(data))
        sol = solver.solve({"q": [0.0, 3.14159265], "dq": [0.0, 0.0]}, 0.0)
        tol = solver.problem.solver.constraint_tolerance
        assert sol.status == "converged", (sigma, sol.status, sol.message)
        assert max(c.violation for c in sol.constraints) <= tol
        lam = np.array([c.multiplier for c in sol.constraints])
        assert lam.max() > 0.0  # the bound is active somewhere on the swing-up
        multipliers.append(lam)
    for lam in multipliers[1:]:
        np.testing.assert_allclose(lam, multipliers[0], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("prepare", [False, True], ids=["plain", "prepared"])
def test_levenberg_marquardt_swings_up_with_hard_bounds(prepare: bool) -> None:
    """Levenberg-Marquardt retries a rejected trial on a tick's last iteration too. It gave
    up after the first rejection there before: 56 of 60 ticks `constraint_violation`, never up
    (plain) or 1 diverged tick (prepared), measured with bench.hard_sigma's problem;
    after, up at 1.05-1.1 s."""
    data = _problem(1e-3).model_dump(mode="json", exclude_unset=True)
    data["solver"]["type"] = "levenberg_marquardt"
    problem = Problem.model_validate(data)
    result = run(problem, graphmpc_controller(problem, prepare=prepare), "lm", TICKS)
    statuses = [t.status for t in result.ticks]
    assert "diverged" not in statuses and statuses.count("constraint_violation") <= 2, statuses
    up = swing_up_time(result.trajectory)
    assert up is not None and up <= SWING_UP_S, up
