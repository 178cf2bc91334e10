"""`graphmpc bench`: the JSON it writes, the baselines, the sweeps (short runs, no timing) and the
generic plant (closed forms, and the eq. (24) plant it replaced)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import yaml

from bench.closed_loop import dfbc_controller, run
from bench.plant import Plant
from schemas.load import load_problem
from schemas.problem import Problem
from tests.conftest import rover_dict

ROVER = rover_dict(
    reference={
        "type": "waypoints",
        "points": [{"t": 0.0, "position": [0.0, 0.0]}, {"t": 4.0, "position": [2.0, 1.0]}],
    },
    factors=[
        {"type": "dynamics", "sigma": {"pose": 0.01}},
        {"type": "reference", "sigma": {"pose": [0.2, 0.2, 1.0]}},
        {"type": "control_reference", "sigma": 2.0},
        {"type": "control_rate", "sigma": 1.0},
        {"type": "control_bounds", "sigma": 0.01},
        {"type": "cbf", "alpha": 1.0, "margin": 0.1, "sigma": 0.05},
    ],
    obstacles=[{"name": "rock", "shape": "sphere", "center": [1.0, 0.6], "radius": 0.2}],
)

DOUBLE_INTEGRATOR = {
    "name": "puck",
    "model": {"type": "expression", "dynamics": {"p": "v", "v": "a"}, "integrator": "euler"},
    "state": {"p": "R2", "v": "R2"},
    "controls": {"a": {"dim": 2}},
    "horizon": {"steps": 10, "dt": 0.1},
    "reference": {"type": "setpoint", "state": {"p": [1.0, 0.0]}},
    "factors": [
        {"type": "dynamics", "sigma": {"p": 0.01, "v": 0.01}},
        {"type": "reference", "sigma": {"p": 0.1}},
        {"type": "control_reference", "sigma": 1.0},
    ],
    "initial_state": {"p": [0.0, 0.0], "v": [0.0, 0.0]},
}


def _bench(tmp_path, *extra: str) -> dict:
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "service.cli", "bench", "--ticks", "20", "--no-progress"]
    res = subprocess.run([*cmd, *extra, "--json", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "median ms" in res.stdout
    return json.loads(out.read_text())


def test_bench_json_has_both_controllers_the_ratios_and_trajectories(tmp_path) -> None:
    data = _bench(tmp_path, "problems/circle.yaml", "--baseline", "casadi", "--rate-lag", "0.05")
    assert data["problem"] == "circle" and data["ticks"] == 20
    assert data["plant"] == {"rate_time_constant": 0.05}
    for name in ("graphmpc", "casadi"):
        r = data[name]
        assert set(r["tick_ms"]) >= {"median", "p95", "p99"}
        assert r["iterations"]["median"] >= 1
        assert r["tracking_rmse_m"] >= 0.0 and r["min_clearance_m"] > 0.0
        traj = r["trajectory"]
        assert [s["t"] for s in traj] == pytest.approx([0.05 * i for i in range(21)])
        assert traj[0]["state"] == load_problem("problems/circle.yaml").initial_state
        assert all(len(s["state"]["R"]) == 4 and len(s["state"]["p"]) == 3 for s in traj)
        assert traj[-1]["state"]["p"][1] > 1.0  # it flew along the circle
    assert data["ratios"]["median_vs_casadi_median"] > 0.0


def test_bench_runs_an_se2_rover_against_the_baseline(tmp_path) -> None:
    path = tmp_path / "rover.yaml"
    path.write_text(yaml.safe_dump(ROVER))
    data = _bench(tmp_path, str(path), "--baseline", "casadi")
    assert data["tracking"] == "position"
    for name in ("graphmpc", "casadi"):
        r = data[name]
        assert r["min_clearance_m"] is not None and r["tracking_rmse_m"] < 0.5
        assert len(r["trajectory"][-1]["state"]["pose"]) == 3
    assert data["casadi"]["failed_ticks"] == 0
    for name in ("graphmpc", "casadi"):
        r = data[name]
        assert r["failed_ticks"] == 0
        assert len(r["trajectory"][-1]["state"]["pose"]) == 3


def test_prepare_reports_the_preparation_beside_the_feedback_tick(tmp_path) -> None:
    """--prepare: graphmpc (soft and hard) prepares each next tick after replying; the JSON
    and the table report the preparation's time beside the tick's (no timing asserted)."""
    data = _bench(tmp_path, "problems/circle.yaml", "--prepare", "--hard", "--profile")
    for name in ("graphmpc", "graphmpc-hard"):
        r = data[name]
        assert set(r["prepare_ms"]) == {"median", "p99"} and r["prepare_ms"]["median"] > 0.0
        assert r["failed_ticks"] == 0 and r["tracking_rmse_m"] < 0.5
        assert set(r["profile_ms"]) >= {"kernel", "linearize", "elimination", "report"}


def test_a_current_acts_on_a_kinematic_rover(tmp_path) -> None:
    calm = _bench(tmp_path, "problems/rover.yaml")
    windy = _bench(tmp_path, "problems/rover.yaml", "--wind", "0.4", "0")
    assert windy["plant"] == {"wind": [0.4, 0.0]}
    assert windy["graphmpc"]["tracking_rmse_m"] > calm["graphmpc"]["tracking_rmse_m"]


def test_plant_parameter_mismatch_shows_in_the_boat_rmse(tmp_path) -> None:
    own = _bench(tmp_path, "problems/boat.yaml", "--ticks", "120")
    heavy = _bench(tmp_path, "problems/boat.yaml", "--ticks", "120", "--plant", "m=12")
    assert heavy["plant"] == {"parameters": {"m": 12.0}}
    assert heavy["graphmpc"]["tracking_rmse_m"] > own["graphmpc"]["tracking_rmse_m"]
    assert "clipped_ticks" in heavy["graphmpc"]


def test_plant_refuses_an_unknown_parameter(tmp_path) -> None:
    cmd = [sys.executable, "-m", "service.cli", "bench", "problems/boat.yaml", "--ticks", "2"]
    res = subprocess.run(
        [*cmd, "--no-progress", "--plant", "mass=3"], capture_output=True, text=True
    )
    assert res.returncode == 2 and "no parameter 'mass'" in res.stderr


def test_a_baseline_that_cannot_fly_the_model_says_which_can(tmp_path) -> None:
    cmd = [sys.executable, "-m", "service.cli", "bench", "problems/rover.yaml", "--ticks", "2"]
    res = subprocess.run(
        [*cmd, "--no-progress", "--baseline", "dfbc"], capture_output=True, text=True
    )
    assert res.returncode == 2 and "--baseline casadi runs any model" in res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.slow
def test_horizon_sweep_runs_each_level(tmp_path) -> None:
    data = _bench(tmp_path, "problems/circle.yaml", "--sweep", "horizon=5,10")
    assert [r["sweep"]["horizon"] for r in data["results"]] == [5, 10]


@pytest.mark.slow
def test_obstacle_sweep_changes_the_obstacle_count(tmp_path) -> None:
    data = _bench(tmp_path, "problems/circle.yaml", "--sweep", "obstacles=0,4")
    levels = data["results"]
    assert levels[0]["graphmpc"]["min_clearance_m"] is None
    assert levels[1]["graphmpc"]["min_clearance_m"] > 0.0


@pytest.mark.slow
def test_iteration_sweep_sets_the_realtime_iterations(tmp_path) -> None:
    data = _bench(tmp_path, "problems/circle.yaml", "--sweep", "iterations=1,3")
    levels = data["results"]
    assert [r["sweep"]["iterations"] for r in levels] == [1, 3]
    one, three = (r["graphmpc"]["iterations"]["median"] for r in levels)
    # a tick adds iterations (constraint_iterations) only while its plan is off the model
    assert 1 <= one < three and three >= 3


def test_dfbc_baseline_tracks_the_figure_eight() -> None:
    p = load_problem("problems/figure_eight.yaml")
    result = run(p, dfbc_controller(p), "dfbc", 120, plant_options={"rate_time_constant": 0.05})
    assert result.summary()["tracking_rmse_m"] < 0.2


# -------------------------------------------------------------------------------- the plant


def test_unicycle_at_constant_v_w_drives_a_circle_of_radius_v_over_w() -> None:
    plant = Plant(Problem.model_validate(ROVER))
    v, w, dt = 0.8, 0.5, 0.1
    for _ in range(40):
        plant.step([v, w], dt)
    t = 40 * dt
    r = v / w  # centre (0, r): x = r sin(wt), y = r (1 - cos(wt)), heading wt
    expected = [r * math.sin(w * t), r * (1 - math.cos(w * t)), w * t]
    np.testing.assert_allclose(plant.x["pose"], expected, atol=1e-12)
    assert plant.state()["pose"] == pytest.approx(expected, abs=1e-12)


def test_double_integrator_is_exact_under_a_held_force() -> None:
    plant = Plant(Problem.model_validate(DOUBLE_INTEGRATOR), substeps=1)
    a = np.array([0.3, -0.2])
    for _ in range(25):
        plant.step(a, 0.1)
    t = 2.5
    np.testing.assert_allclose(plant.x["p"], 0.5 * a * t * t, atol=1e-12)
    np.testing.assert_allclose(plant.x["v"], a * t, atol=1e-12)
    # wind on a force that does not read the velocity changes nothing
    windy = Plant(Problem.model_validate(DOUBLE_INTEGRATOR), wind=[1.0, 2.0])
    windy.step(a, 0.1)
    np.testing.assert_allclose(windy.x["v"], a * 0.1, atol=1e-12)


@pytest.mark.parametrize(
    "options",
    [{}, {"rate_time_constant": 0.05}, {"wind": [1.0, -0.5, 0.2], "rate_time_constant": 0.08}],
)
def test_quadrotor_plant_matches_the_eq24_plant(options: dict) -> None:
    """The generic plant reproduces service.sim.plant's eq. (24) plant (drag, rate lag, wind)."""
    from service.sim.plant import make_plant

    p = load_problem("problems/circle.yaml")
    new, old = Plant(p, **options), make_plant(p, **options)
    rng = np.random.default_rng(0)
    for _ in range(40):
        u = np.concatenate([rng.normal(0.0, 1.0, 3), [10.0 + rng.normal()]])
        new.step(u, 0.05)
        old.step(u[:3], u[3], 0.05)
    a, b = new.state(), old.state()
    for c in a:
        np.testing.assert_allclose(a[c], b[c], atol=1e-5)
