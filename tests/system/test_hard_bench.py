"""`graphmpc bench --hard --barrier-sigma 0.5`: the acceptance of issue 10 as a CLI run, soft
and hard mode (and IPOPT) in one table and one JSON. Closed-loop figures only; no timing is
asserted (docs/constraints.md has the measured table and its command)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from schemas.load import load_problem


# static_obstacle (110 ticks) is not run here: tests/unit/test_hard_constraints.py's
# test_closed_loop_hard_barrier_keeps_the_margin_where_soft_cuts_into_it flies the very problems
# this command builds (`with_barrier_sigma(.., 0.5)`, then `hardened`) in process for as many
# ticks, and asserts all of the below of them (the soft violation against 10x the tolerance).
@pytest.mark.parametrize(
    "name, ticks", [pytest.param("moving_obstacle", 120, marks=pytest.mark.slow), ("rover", 120)]
)
def test_hard_mode_keeps_the_margin_soft_mode_cuts_into(tmp_path, name: str, ticks: int) -> None:
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "service.cli", "bench", f"problems/{name}.yaml", "--hard"]
    cmd += ["--barrier-sigma", "0.5", "--ticks", str(ticks), "--no-progress"]
    res = subprocess.run([*cmd, "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "graphmpc-hard" in res.stdout and "hard median / graphmpc median" in res.stdout
    data = json.loads(out.read_text())
    problem = load_problem(f"problems/{name}.yaml")
    margin = problem.factor("cbf" if problem.factor("cbf") else "vcbf").margin
    tol = problem.solver.constraint_tolerance
    soft, hard = data["graphmpc"], data["graphmpc-hard"]
    assert soft["min_clearance_m"] < hard["min_clearance_m"]
    assert soft["max_first_step_barrier_violation"] > tol  # soft mode bends the barrier
    assert hard["max_first_step_barrier_violation"] <= tol
    assert hard["min_clearance_m"] >= margin - 0.05, hard["min_clearance_m"]
    assert hard["failed_ticks"] == 0
    assert data["ratios"]["hard_median_vs_soft_median"] > 0.0
