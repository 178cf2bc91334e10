"""`graphmpc run` flies every shipped kind of model, not just the quadrotor preset: the rover,
the car, the quadrotor written as expressions and a user-written boat (problems/boat.yaml),
each for 15 s, ending near its reference."""

from __future__ import annotations

import re
import subprocess

import pytest
import yaml

from service.processes import endpoint, free_port, python_cli

pytestmark = pytest.mark.timeout(150)
MAX_END_ERROR_M = 1.5


def _run(path: str, *extra: str, duration: float = 15.0) -> tuple[int, str, str]:
    cmd = [*python_cli(), "run", path, "--duration", str(duration), "--no-dashboard"]
    cmd += ["--listen", endpoint(free_port()), *extra]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return res.returncode, res.stdout, res.stderr


def _end_error(out: str) -> float:
    found = re.findall(r"tracking error (\d+\.\d+) m", out)
    assert found, out
    return float(found[-1])


@pytest.mark.parametrize(
    "path",
    [
        "problems/rover.yaml",  # make test flies one model in-process; the PX4 path is below
        pytest.param("problems/car.yaml", marks=pytest.mark.slow),
        pytest.param("problems/quadrotor_expression.yaml", marks=pytest.mark.slow),
        pytest.param("problems/boat.yaml", marks=pytest.mark.slow),
    ],
)
def test_run_flies_the_model_for_15_s_and_ends_near_the_reference(path: str) -> None:
    code, out, err = _run(path)
    assert code == 0, out[-2000:] + err[-2000:]
    assert "SIMULATOR" in out
    t_end = re.findall(r"stopped at t = (\d+\.\d+) s", out)
    bridge = "vehicle OFFBOARD" in out  # over MAVLink: the takeoff is part of the 15 s
    assert t_end and float(t_end[-1]) >= (11.0 if bridge else 14.5), out[-2000:]
    # quadrotor_expression is the quadrotor preset written out: PX4 flies it, the rest in-process
    assert bridge == path.endswith("quadrotor_expression.yaml"), out[-2000:]
    assert _end_error(out) < MAX_END_ERROR_M, out[-2000:]


def test_a_rover_with_a_px4_block_drives_through_the_mavsdk_bridge(tmp_path) -> None:
    """A velocity_body mapping: the ground simulator on MAVLink, PX4's body-velocity setpoints."""
    data = yaml.safe_load(open("problems/rover.yaml"))
    data["px4"] = {"setpoint": "velocity_body", "velocity": "[v, 0, 0]", "yaw_rate": "w"}
    path = tmp_path / "rover_px4.yaml"
    path.write_text(yaml.safe_dump(data))
    code, out, err = _run(str(path))
    assert code == 0, out[-2000:] + err[-2000:]
    assert "ground vehicle" in out and "vehicle OFFBOARD" in out, out[-2000:]
    assert "FAILSAFE" not in err, err[-2000:]
    assert _end_error(out) < MAX_END_ERROR_M, out[-2000:]


POINT = """
name: point
description: A 3-D point mass on a circle, flown by PX4's position controller.
model: {type: expression, position: p, dynamics: {p: v, v: a}, integrator: rk4}
state: {p: R3, v: R3}
controls: {a: {dim: 3, min: [-3.0, -3.0, -3.0], max: [3.0, 3.0, 3.0]}}
horizon: {steps: 20, dt: 0.05}
reference: {type: circle, radius: 2.0, speed: 1.0, height: 1.0}
factors:
  - {type: dynamics, sigma: {p: 0.01, v: 0.01}}
  - {type: reference, sigma: {p: 0.1, v: 0.5}}
  - {type: control_reference, sigma: 2.0}
  - {type: control_bounds, sigma: 0.01}
initial_state: {p: [2.0, 0.0, 1.0], v: [0.0, 0.0, 0.0]}
px4: {setpoint: velocity_ned, velocity: "v + 0.3 * a"}
"""


@pytest.mark.slow
def test_a_point_mass_with_velocity_ned_flies_through_the_bridge(tmp_path) -> None:
    """Anything with a 3-D position: velocity setpoints, PX4's position loop on the quadrotor."""
    path = tmp_path / "point.yaml"
    path.write_text(POINT)
    code, out, err = _run(str(path))
    assert code == 0, out[-2000:] + err[-2000:]
    assert "vehicle OFFBOARD" in out and "FAILSAFE" not in err, out[-2000:] + err[-2000:]
    assert _end_error(out) < MAX_END_ERROR_M, out[-2000:]


@pytest.mark.slow
def test_run_boat_with_a_heavier_plant_and_a_current_still_arrives() -> None:
    code, out, err = _run("problems/boat.yaml", "--plant", "m=10", "--wind", "0.1", "0.05")
    assert code == 0, err[-2000:]
    assert _end_error(out) < MAX_END_ERROR_M, out[-2000:]


def test_run_refuses_a_parameter_the_model_does_not_have() -> None:
    code, _, err = _run("problems/rover.yaml", "--plant", "mass=3", duration=1)
    assert code == 2
    assert "--plant mass" in err and "no parameter" in err


def test_the_mavlink_simulator_points_a_model_it_cannot_fly_to_run() -> None:
    cmd = [*python_cli(), "sim", "--problem", "problems/boat.yaml", "--duration", "1"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "graphmpc run FILE" in res.stderr and "velocity_body" in res.stderr


def test_check_names_a_bad_px4_field(tmp_path) -> None:
    data = yaml.safe_load(open("problems/rover.yaml"))
    data["px4"] = {"setpoint": "velocity_body", "velocity": "[v, 0]", "yaw_rate": "w"}
    path = tmp_path / "rover.yaml"
    path.write_text(yaml.safe_dump(data))
    res = subprocess.run(
        [*python_cli(), "check", str(path)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode != 0 and "px4.velocity" in res.stdout + res.stderr
