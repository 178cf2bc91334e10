"""Every shipped problem's closed-loop solution is what the hand-written factor layer gave
before the factor compiler replaced it (tests/data/regression_v1.json, recorded with
tests/regression_run.py on the old code)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.regression_run import run

SNAPSHOT = json.loads((Path(__file__).parent / "data" / "regression_v1.json").read_text())


def _flat(ticks: list[dict], key: str) -> np.ndarray:
    return np.array([x for tick in ticks for row in tick[key] for v in row.values() for x in v])


@pytest.mark.parametrize("name", sorted(SNAPSHOT))
def test_solution_unchanged(name: str) -> None:
    got = run(f"problems/{name}")
    want = SNAPSHOT[name]
    assert [t["status"] for t in got] == [t["status"] for t in want]
    for key in ("controls", "states"):
        a, b = _flat(got, key), _flat(want, key)
        assert a.shape == b.shape
        assert np.max(np.abs(a - b)) < 1e-6, (key, float(np.max(np.abs(a - b))))
