"""The acados baseline (`graphmpc bench --baseline acados`): generated, compiled with gcc and run
in the bench's closed loop on a shipped problem; it tracks as graphmpc does. Needs the wheel
`make acados` installs (make test depends on it); skipped, saying so, where it is absent."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench import acados_env
from bench.closed_loop import graphmpc_controller, run
from schemas.load import load_problem

ROOT = Path(__file__).resolve().parents[2]
ROVER = ROOT / "problems" / "rover.yaml"

pytestmark = pytest.mark.skipif(acados_env.missing() is not None, reason=str(acados_env.missing()))


def test_acados_template_shares_the_projects_casadi() -> None:
    import casadi

    at = acados_env.acados_template()
    assert casadi.__version__ == "3.8.2"
    assert not Path(casadi.__file__).resolve().is_relative_to(acados_env.wheel_dir().resolve())
    assert Path(at.__file__).resolve().is_relative_to(acados_env.wheel_dir().resolve())


@pytest.mark.parametrize("mode", ["realtime", "converge"])
def test_rover_tracks_like_graphmpc_past_the_rock(mode: str) -> None:
    """rover.yaml (SE(2), rk4, a CBF around a rock) for 40 ticks: no failed tick, tracking RMSE
    within 1.5x graphmpc's (0.061 m vs graphmpc's on the development machine) and no collision."""
    from bench.acados_baseline import controller

    problem = load_problem(ROVER)
    ctl = controller(problem, mode)
    ours = run(problem, ctl, "acados", 40).summary(trajectory=False)
    ref = run(problem, graphmpc_controller(problem), "graphmpc", 40).summary(trajectory=False)
    assert ours["failed_ticks"] == 0
    assert ours["tracking_rmse_m"] <= 1.5 * ref["tracking_rmse_m"]
    assert ours["min_clearance_m"] > 0.0
    assert len(ctl.solver_ms) == 40 and np.all(np.asarray(ctl.solver_ms) > 0.0)
    plan = ctl.mpc.plan_states()
    assert len(plan) == problem.horizon.steps + 1 and set(plan[0]) == set(problem.state)


def test_bench_command_reports_acados(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "service.cli", "bench", str(ROVER), "--ticks", "10"]
    cmd += ["--baseline", "acados", "--no-progress", "--json", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert "acados" in res.stdout and "graphmpc median / acados median" in res.stdout
    data = json.loads(out.read_text())
    assert data["acados"]["failed_ticks"] == 0
    assert data["acados"]["solver_ms"]["median"] > 0.0
    assert data["ratios"]["median_vs_acados_median"] > 0.0
