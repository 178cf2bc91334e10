"""The scripts in examples/ run as they are and print what they promise."""

from __future__ import annotations

import subprocess
import sys

import pytest

EXPECT = {
    "examples/solve_once.py": "largest whitened residuals:",
    "examples/receding_horizon.py": "clearance",
    "examples/zenoh_solve.py": "circle: ok",
    "examples/realtime_iteration.py": "120 ticks, 120 prepared",
}


@pytest.mark.parametrize("script", sorted(EXPECT))
def test_example_runs(script: str) -> None:
    res = subprocess.run([sys.executable, script], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert EXPECT[script] in res.stdout
