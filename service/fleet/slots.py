"""The neighbour slots of one solve: a Neighbourhood's windows at this solve's step times written
into the compiled problem's `neighbours` parameters (service/parameters.py), nearest first."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from schemas.fleet import wire_translation
from schemas.problem import Problem
from service.fleet.neighbours import Neighbourhood, Shape


def neighbourhood_for(instance: str, problem: Problem) -> Neighbourhood | None:
    """The Neighbourhood of a problem with `neighbours:`, else None."""
    if problem.neighbours is None:
        return None
    hood = Neighbourhood(problem.neighbours, instance, problem.position_dim)
    hood.own_shape = Shape.of(problem)
    return hood


def own_position(hood: Neighbourhood, state: Any) -> np.ndarray | None:
    """This vehicle's position from a request's state (wire values), None if it has none (the
    solve refuses such a state itself)."""
    shape = hood.own_shape
    value = state.get(shape.component) if isinstance(state, dict) and shape else None
    if not isinstance(value, list):
        return None
    try:
        p = np.asarray(wire_translation(shape.manifold, value), dtype=float)
    except (TypeError, ValueError):
        return None
    return p if np.all(np.isfinite(p)) else None


def write_slots(solver: Any, hood: Neighbourhood, t: float, state: Any = None) -> None:
    """The slots of `solver` (a service.solver.Solver compiled from hood's problem) for a solve
    at t from `state` (None: a preparation, ordered by the last position seen)."""
    from service import parameters  # CasADi: imported with the first compiled problem

    if not (isinstance(t, int | float) and math.isfinite(t)):
        return  # the solve refuses such a t itself; the slots keep the last tick's
    problem = solver.problem
    pos = own_position(hood, state) if state is not None else None
    if pos is not None:
        hood.last_position = pos
    count = problem.horizon.steps + 1
    windows = hood.windows(float(t), problem.horizon.dt, count, hood.last_position)
    parameters.set_neighbours(solver.program, windows, hood.d)
    al = getattr(solver, "multipliers", None)
    if al and hood.reassigned:  # hard slots: a new neighbour starts from lambda 0, rho_0
        al.reset_rows("neighbour", hood.reassigned)
