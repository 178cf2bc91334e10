"""The closed-loop run the regression snapshot was recorded with: a few receding-horizon ticks
of every shipped quadrotor/attitude problem, the plant being the solver's own prediction."""

from __future__ import annotations

from schemas.load import load_problem
from service.solver import Solver

TICKS = 4


def run(path: str) -> list[dict]:
    problem = load_problem(path)
    solver = Solver(problem)
    state = {c: list(v) for c, v in problem.initial_state.items()}
    dt = problem.horizon.dt
    out = []
    for tick in range(TICKS):
        sol = solver.solve(state, tick * dt)
        out.append({"status": sol.status, "controls": sol.controls, "states": sol.states})
        state = sol.states[1]
    return out
