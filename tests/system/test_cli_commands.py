"""`graphmpc check` and `graphmpc solve` as a user runs them: a child process per command on the
shipped problems, its exit code and its output."""

from __future__ import annotations

import glob
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from schemas.load import load_problem
from schemas.messages import Solution

pytestmark = pytest.mark.timeout(120)

SHIPPED = sorted(glob.glob("problems/*.yaml"))
EXPRESSION_FILES = ["rover", "car", "cartpole", "quadrotor_expression"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_check_command_exit_codes(tmp_path: Path) -> None:
    ok = _cli("check", *SHIPPED)
    assert ok.returncode == 0, ok.stderr
    bad = tmp_path / "bad.yaml"
    data = yaml.safe_load(open("problems/circle.yaml"))
    data["horizon"]["dt"] = -1
    bad.write_text(yaml.safe_dump(data))
    res = _cli("check", str(bad))
    assert res.returncode == 2
    assert res.stderr.strip() == f"{bad}: horizon.dt: Input should be greater than 0"


def test_shipped_expression_problems_check() -> None:
    res = _cli("check", *(f"problems/{name}.yaml" for name in EXPRESSION_FILES))
    assert res.returncode == 0, res.stderr
    assert res.stdout.count(": ok (") == len(EXPRESSION_FILES)


def test_solve_command_prints_a_solution_with_one_control_per_step() -> None:
    circle = load_problem("problems/circle.yaml")
    res = _cli("solve", "problems/circle.yaml", "--json")
    assert res.returncode == 0, res.stderr
    sol = Solution.model_validate_json(res.stdout)
    assert sol.status == "ok" and len(sol.controls) == circle.horizon.steps
