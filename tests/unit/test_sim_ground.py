"""The ground simulator (service.sim.ground): body-velocity setpoints decoded as PX4 takes them
and flown through the rover's own model; standing still outside offboard."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink

from schemas.problem import Problem
from service.sim.ground import GroundVehicle, flies_on_the_ground
from service.sim.setpoints import decode_position_target

ROVER_PX4 = {"setpoint": "velocity_body", "velocity": "[v, 0, 0]", "yaw_rate": "w"}


def _rover() -> Problem:
    data = yaml.safe_load(open("problems/rover.yaml"))
    data["px4"] = ROVER_PX4
    return Problem.model_validate(data)


def _body_velocity(forward: float, yaw_rate_frd: float) -> mavlink.MAVLink_message:
    # MAVSDK's set_velocity_body: BODY_NED, position/acceleration/yaw ignored, yaw rate used
    mask = 0b0000_0101_1100_0111
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, mask, 0, 0, 0, forward, 0, 0, 0, 0, 0, 0, yaw_rate_frd
    )


def test_a_body_frame_setpoint_is_a_flu_body_velocity_and_yaw_rate() -> None:
    sp, _ = decode_position_target(_body_velocity(0.9, 0.3), 5.0)
    assert sp.kind == "velocity_body" and sp.received == 5.0
    np.testing.assert_allclose(sp.v, [0.9, 0.0, 0.0])
    assert sp.yaw_rate == pytest.approx(-0.3)  # FRD z is down: counter-clockwise is negative
    assert decode_position_target(_body_velocity(math.nan, 0.0), 5.0) is None


def test_only_a_velocity_body_mapping_of_one_pose_drives_on_the_ground() -> None:
    assert flies_on_the_ground(_rover())
    assert not flies_on_the_ground(
        Problem.model_validate(yaml.safe_load(open("problems/rover.yaml")))
    )
    with pytest.raises(ValueError, match="graphmpc run FILE"):
        GroundVehicle(Problem.model_validate(yaml.safe_load(open("problems/car.yaml"))))


def test_offboard_drives_the_setpoint_and_hold_stands_still() -> None:
    v = GroundVehicle(_rover(), target="127.0.0.1:9")  # never started: no socket
    now = time.monotonic()
    sp, content = decode_position_target(_body_velocity(0.8, -0.5), now)
    v.accept_setpoint(sp, content)
    assert v.modes.request_arm(True, False) == mavlink.MAV_RESULT_ACCEPTED
    assert v.modes.request_mode("OFFBOARD", "test", v.setpoint, now) == mavlink.MAV_RESULT_ACCEPTED
    u = v._command(now)
    np.testing.assert_allclose(u, [0.8, 0.5], atol=1e-9)  # v forward, w counter-clockwise
    v.plant.step(u, 1.0)
    assert v.plant.x["pose"][0] > 0.5 and v.plant.x["pose"][2] == pytest.approx(0.5)
    assert v.modes.request_mode("TAKEOFF", "test", v.setpoint, now) == mavlink.MAV_RESULT_DENIED
    # setpoints stop for longer than COM_OF_LOSS_T: PX4's offboard-loss failsafe, Hold
    u = v._command(now + 2.0)
    assert v.mode == "HOLD"
    np.testing.assert_allclose(u, [0.0, 0.0], atol=1e-9)
