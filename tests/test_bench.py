"""`graphmpc bench`: the JSON it writes, the baselines and the sweeps (short runs, no timing)."""

from __future__ import annotations

import json
import subprocess
import sys

from bench.closed_loop import dfbc_controller, run
from schemas.load import load_problem


def _bench(tmp_path, *extra: str) -> dict:
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "service.cli", "bench", "--ticks", "20", "--no-progress"]
    res = subprocess.run([*cmd, *extra, "--json", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "median ms" in res.stdout
    return json.loads(out.read_text())


def test_bench_json_has_both_controllers_and_the_ratios(tmp_path) -> None:
    data = _bench(tmp_path, "problems/circle.yaml", "--baseline", "casadi")
    assert data["problem"] == "circle" and data["ticks"] == 20
    for name in ("graphmpc", "casadi"):
        r = data[name]
        assert set(r["tick_ms"]) >= {"median", "p95", "p99"}
        assert r["iterations"]["median"] >= 1
        assert r["tracking_rmse_m"] >= 0.0 and r["min_clearance_m"] > 0.0
    assert data["ratios"]["median_vs_casadi_median"] > 0.0


def test_horizon_sweep_runs_each_level(tmp_path) -> None:
    data = _bench(tmp_path, "problems/circle.yaml", "--sweep", "horizon=5,10")
    assert [r["sweep"]["horizon"] for r in data["results"]] == [5, 10]


def test_obstacle_sweep_changes_the_obstacle_count(tmp_path) -> None:
    data = _bench(tmp_path, "problems/circle.yaml", "--sweep", "obstacles=0,4")
    levels = data["results"]
    assert levels[0]["graphmpc"]["min_clearance_m"] is None
    assert levels[1]["graphmpc"]["min_clearance_m"] > 0.0


def test_dfbc_baseline_tracks_the_figure_eight() -> None:
    p = load_problem("problems/figure_eight.yaml")
    result = run(p, dfbc_controller(p), "dfbc", 120, plant_options={"rate_time_constant": 0.05})
    assert result.summary()["tracking_rmse_m"] < 0.2
