"""Every shipped problem's closed-loop solution is what it was when the model became a
constraint (tests/data/regression_v2.json, recorded with tests/unit/regression_run.py when the
dynamics were first held exactly, issue 20; v1 held the hand-written factor layer's answers,
which weighed the model)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from schemas.messages import OK_STATUSES
from tests.unit.regression_run import run

SNAPSHOT = json.loads((Path(__file__).parents[1] / "data" / "regression_v2.json").read_text())


def _flat(ticks: list[dict], key: str) -> np.ndarray:
    return np.array([x for tick in ticks for row in tick[key] for v in row.values() for x in v])


@pytest.mark.parametrize("name", sorted(SNAPSHOT))
def test_solution_unchanged(name: str) -> None:
    got = run(f"problems/{name}")
    want = SNAPSHOT[name]
    # the snapshot predates constraint_violation: a tick that bends a soft constraint beyond
    # solver.violation_tolerance now says so, the numbers (below) are unchanged
    got_status = [t["status"] for t in got]
    want_status = [t["status"] for t in want]
    assert len(got_status) == len(want_status)
    for g, w in zip(got_status, want_status, strict=True):
        assert g == w or (g == "constraint_violation" and w in OK_STATUSES), (got_status, w)
    for key in ("controls", "states"):
        a, b = _flat(got, key), _flat(want, key)
        assert a.shape == b.shape
        assert np.max(np.abs(a - b)) < 1e-6, (key, float(np.max(np.abs(a - b))))


def test_casadi_virtual_machine_gives_the_native_kernels_answer() -> None:
    """The fallback without a C compiler evaluates the same functions in CasADi's VM."""
    from schemas.load import load_problem
    from service.solver import Solver

    problem = load_problem("problems/circle.yaml")
    native, vm = Solver(problem, backend="native"), Solver(problem, backend="casadi")
    assert native.program.library.backend == "native"
    assert vm.program.library.backend == "casadi"
    state = {c: list(v) for c, v in problem.initial_state.items()}
    for tick in range(3):
        a, b = native.solve(state, tick * 0.05), vm.solve(state, tick * 0.05)
        ua = np.array([x for u in a.controls for v in u.values() for x in v])
        ub = np.array([x for u in b.controls for v in u.values() for x in v])
        assert np.max(np.abs(ua - ub)) < 1e-9
        state = a.states[1]
