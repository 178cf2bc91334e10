"""Solver.solve(detail=...): a lower level is judged as the full one is, flies the same plan,
and `Solver.expand` gives back exactly the full Solution a full solve would have given."""

from __future__ import annotations

import pytest

from schemas.load import load_problem
from service.solver import Solver

TIMED = {"solve_ms"}  # the only field two identical solves may differ in


def _problem(path: str):
    if path.endswith(":hard"):  # every barrier and the control bounds hard (constraints)
        from bench.closed_loop import hardened

        return hardened(load_problem(path.removesuffix(":hard")))
    return load_problem(path)


def _flight(path: str, detail: str, ticks: int, prepare: bool = False) -> list:
    """`ticks` solves flying each plan's x_1 (taken from its full form), at `detail`."""
    problem = _problem(path)
    solver = Solver(problem)
    x = {c: list(map(float, v)) for c, v in problem.initial_state.items()}
    out = []
    for i in range(ticks):
        t = i * problem.horizon.dt
        if prepare and i:
            solver.prepare(t)
        sol = solver.solve(x, t, detail=detail)
        full = Solver.expand(sol)
        out.append((sol, full))
        x = full.states[1]
    return out


@pytest.mark.parametrize(
    "path", ["problems/circle.yaml", "problems/rover.yaml", "problems/circle.yaml:hard"]
)
@pytest.mark.parametrize("prepare", [False, True])
def test_a_lower_detail_expands_to_the_full_solve_and_flies_the_same(path, prepare) -> None:
    full = _flight(path, "full", 6, prepare)
    for detail in ("plan", "first_control"):
        low = _flight(path, detail, 6, prepare)
        for (f, f_again), (sol, expanded) in zip(full, low, strict=True):
            assert f_again is f  # a full Solution expands to itself
            assert sol.detail == detail and expanded.detail == "full"
            assert expanded.model_dump(exclude=TIMED) == f.model_dump(exclude=TIMED)
            # what a lower level carries is the full one's, and what it drops is empty
            assert (sol.status, sol.cost, sol.message) == (f.status, f.cost, f.message)
            assert sol.controls == f.controls[: 1 if detail == "first_control" else None]
            assert f.constraints or not path.endswith(":hard")
            assert sol.states == ([] if detail == "first_control" else f.states)
            assert (sol.residuals, sol.reference, sol.obstacles, sol.constraints) == (
                {},
                [],
                [],
                [],
            )


def test_expand_after_later_solves_still_gives_its_own_plan() -> None:
    flight = _flight("problems/circle.yaml", "first_control", 3)
    first, later = flight[0][0], flight[2][1]
    again = Solver.expand(first)  # two solves later: built from what its own solve kept
    assert again.model_dump() == flight[0][1].model_dump()
    assert again.states != later.states


def test_a_lower_detail_from_the_wire_cannot_be_expanded() -> None:
    from schemas.messages import SolveReply

    sol = _flight("problems/circle.yaml", "first_control", 1)[0][0]
    parsed = SolveReply.model_validate_json(
        SolveReply.model_validate({**sol.model_dump(), "instance": "x"}).model_dump_json()
    )
    with pytest.raises(ValueError, match="no solver made"):
        Solver.expand(parsed)
