"""`graphmpc bench` on the acados ports and on a race car whose track curvature is a lookup
table, against the CasADi + IPOPT baseline: both fly every tick, and to the same states (the
ports are one problem to both solvers: cost scaling, L1 rows and tables included). No timing."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from tests.unit.test_acados_ports import RACE

pytestmark = pytest.mark.timeout(900)


def _bench(tmp_path, problem: str, ticks: int) -> dict:
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "service.cli", "bench", problem, "--ticks", str(ticks)]
    cmd += ["--no-progress", "--baseline", "casadi", "--json", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return json.loads(out.read_text())


def _final(run: dict, component: str) -> np.ndarray:
    return np.asarray(run["trajectory"][-1]["state"][component], float)


@pytest.mark.parametrize(
    ("problem", "component", "atol"),
    [
        ("problems/pendulum_on_cart.yaml", "q", 0.02),
        ("problems/chain_mass_3.yaml", "p", 0.01),
    ],
)
def test_a_port_flies_as_the_baseline_does(tmp_path, problem: str, component: str, atol) -> None:
    # 40 ticks: with the model held exactly graphmpc's cold first solves take 30+ iterations
    # and its pendulum swings up later than IPOPT's (upright at ~1 s, not 0.5 s); by 2 s both
    # hold it upright within 0.01 rad of each other (measured)
    data = _bench(tmp_path, problem, 40)
    for name in ("graphmpc", "casadi"):
        assert data[name]["failed_ticks"] == 0, name
    ours, theirs = _final(data["graphmpc"], component), _final(data["casadi"], component)
    np.testing.assert_allclose(ours, theirs, atol=atol)
    assert data["graphmpc"]["max_control_bound_violation"] < 1e-3


def test_a_race_car_on_a_tabled_track_flies_in_bench(tmp_path) -> None:
    path = tmp_path / "frenet_car.yaml"
    path.write_text(yaml.safe_dump(yaml.safe_load(RACE)))
    data = _bench(tmp_path, str(path), 50)
    for name in ("graphmpc", "casadi"):
        assert data[name]["failed_ticks"] == 0, name
        assert _final(data[name], "s")[0] > 8.0  # through the arc of the table
        assert abs(_final(data[name], "e")[0]) < 0.02  # on the centre line
