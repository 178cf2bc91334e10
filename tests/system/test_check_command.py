"""`graphmpc check` on hostile and broken expressions: exit 2, one line naming the field."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROVER = yaml.safe_load(Path("problems/rover.yaml").read_text())

HOSTILE = {
    "__import__('os').system('echo pwned')": "model.dynamics.pose",
    "[v, 0, w].__class__": "model.dynamics.pose",
    "[v, 0, w] * 10**10**10": "model.dynamics.pose",
    "(" * 10000 + "[v, 0, w]" + ")" * 10000: "model.dynamics.pose",
    "[v, 0, thrst]": "model.dynamics.pose: unknown name 'thrst' (col 8)",
    "[v, w]": "model.dynamics.pose: shape (2,) where (3,) is needed",
    "[v for v in w]": "model.dynamics.pose",
}


def _check(tmp_path: Path, data: dict) -> subprocess.CompletedProcess:
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "check", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("expr", list(HOSTILE))
def test_hostile_expression_exits_2_naming_the_field(tmp_path: Path, expr: str) -> None:
    data = dict(ROVER, model=dict(ROVER["model"], dynamics={"pose": expr}))
    out = _check(tmp_path, data)
    assert out.returncode == 2
    assert HOSTILE[expr] in out.stderr
    assert "Traceback" not in out.stderr and "pwned" not in out.stdout + out.stderr


def test_valid_file_reports_its_kernel(tmp_path: Path) -> None:
    out = _check(tmp_path, ROVER)
    assert out.returncode == 0, out.stderr
    assert "kernel" in out.stdout and "compiled in" in out.stdout


def test_wrong_residual_shape_names_the_factor(tmp_path: Path) -> None:
    factors = ROVER["factors"] + [
        {"type": "inequality", "name": "speed", "expr": "[v, w]", "upper": [1, 2, 3], "sigma": 1}
    ]
    out = _check(tmp_path, dict(ROVER, factors=factors))
    assert out.returncode == 2
    assert f"factors[{len(factors) - 1}].upper: needs 2 numbers" in out.stderr
