"""The simulator's setpoint decoding, mode machine and detectors, stepped without a socket."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from schemas.load import load_problem
from service.frames import quat_enu_flu_to_ned_frd
from service.rotations import euler_to_matrix, matrix_to_quat, tilt_of
from service.sim.setpoints import Setpoint, decode_attitude_target, decode_position_target
from service.sim.vehicle import SIM_LABEL, SimVehicle

PROBLEM = load_problem("problems/circle.yaml")
IGNORE_RATES = 7


def attitude_target(q_ned, thrust: float, mask: int = IGNORE_RATES, rates=(0.0, 0.0, 0.0)):
    return mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q_ned), *rates, thrust)


def vehicle(**kw: object) -> SimVehicle:
    """A vehicle that is never started: its physics is stepped by hand, no socket is opened."""
    return SimVehicle.from_problem(PROBLEM, **kw)


def step(veh: SimVehicle, seconds: float) -> None:
    for _ in range(int(round(seconds * veh.rate_hz))):
        veh._physics(1.0 / veh.rate_hz)


def stream(veh: SimVehicle, sp: Setpoint) -> None:
    veh.accept_setpoint(sp, (id(sp),))


# ------------------------------------------------------------------------------ setpoints


def test_attitude_target_as_mavsdk_set_attitude_sends_it():
    # MAVSDK's set_attitude: quaternion NED<-FRD, body rates ignored, thrust 0..1.
    R_enu = euler_to_matrix(0.1, -0.2, 0.3)
    q_ned = quat_enu_flu_to_ned_frd(list(matrix_to_quat(R_enu)))
    sp, _ = decode_attitude_target(attitude_target(q_ned, 0.55), now=1.0)
    assert sp.kind == "attitude" and sp.thrust == pytest.approx(0.55)
    assert np.allclose(sp.R, R_enu, atol=1e-9)
    assert np.all(sp.omega == 0.0)


def test_rate_target_is_converted_frd_to_flu():
    msg = attitude_target([1, 0, 0, 0], 0.5, mask=128, rates=(0.1, 0.2, 0.3))
    sp, _ = decode_attitude_target(msg, now=1.0)
    assert sp.kind == "rates"
    assert sp.omega.tolist() == pytest.approx([0.1, -0.2, -0.3])


@pytest.mark.parametrize(
    "msg",
    [
        attitude_target([1, 0, 0, 0], math.nan),
        attitude_target([0, 0, 0, 0], 0.5),
        attitude_target([math.nan, 0, 0, 0], 0.5),
        attitude_target([1, 0, 0, 0], 0.5, mask=128, rates=(math.inf, 0, 0)),
    ],
)
def test_non_finite_or_zero_setpoints_are_dropped(msg):
    assert decode_attitude_target(msg, now=1.0) is None


def test_position_target_without_position_or_velocity_is_dropped():
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b111111, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0
    )
    assert decode_position_target(msg, now=1.0) is None
    msg.type_mask = 0b111000
    sp, _ = decode_position_target(msg, now=1.0)
    assert sp.p.tolist() == [2.0, 1.0, -3.0]  # NED -> ENU


# ------------------------------------------------------------------------------ modes


def test_offboard_needs_streaming_setpoints_and_falls_back_to_hold():
    veh = vehicle(airborne=True, com_of_loss_t=0.5)
    now = time.monotonic()
    assert veh.modes.request_mode("OFFBOARD", "test", None, now) == mavlink.MAV_RESULT_DENIED
    sp = Setpoint(kind="rates", received=now, thrust=0.5)
    stream(veh, sp)
    assert veh.modes.request_mode("OFFBOARD", "test", sp, now) == mavlink.MAV_RESULT_ACCEPTED
    veh.modes.command(sp, now + 0.4)
    assert veh.mode == "OFFBOARD"
    veh.modes.command(sp, now + 0.6)  # COM_OF_LOSS_T passed: PX4's failsafe, Hold
    assert veh.mode == "HOLD"
    assert any("offboard setpoints lost" in e for _, e in veh.events)


def test_manual_modes_and_disarm_in_air_are_refused():
    veh = vehicle(airborne=True)
    now = time.monotonic()
    assert veh.modes.request_mode("MANUAL", "test", None, now) == mavlink.MAV_RESULT_DENIED
    assert veh.modes.request_arm(False, force=False) == mavlink.MAV_RESULT_DENIED
    assert veh.armed
    assert veh.modes.request_arm(False, force=True) == mavlink.MAV_RESULT_ACCEPTED
    assert not veh.armed


def test_airborne_hold_hovers_in_place():
    veh = vehicle(airborne=True)
    p0 = np.array(veh.plant.p)
    step(veh, 2.0)
    assert veh.armed and not veh.on_ground
    assert np.linalg.norm(veh.plant.p - p0) < 0.05


def test_attitude_setpoint_levels_a_tilted_vehicle():
    # C's bridge sends level attitude + hover thrust when its plan is too old.
    veh = vehicle(airborne=True)
    veh.plant.R = euler_to_matrix(0.6, -0.4, 0.0)
    sp = Setpoint(kind="attitude", received=time.monotonic(), thrust=0.5, R=np.eye(3))
    stream(veh, sp)
    veh.modes.set_mode("OFFBOARD", "test")
    for _ in range(10):
        sp.received = time.monotonic()
        step(veh, 0.1)
    assert veh.mode == "OFFBOARD" and veh.armed
    assert math.degrees(tilt_of(veh.plant.R)) < 2.0
    assert abs(veh.plant.v[2]) < 0.5  # hover thrust holds the height


# -------------------------------------------------------------------------- detectors


def test_held_body_rate_flip_trips_the_failure_detector_and_disarms():
    # A held roll rate (a stalled offboard computer whose last setpoint is repeated) flips it.
    veh = vehicle(airborne=True, position=(0.0, 0.0, 20.0))
    sp = Setpoint(kind="rates", received=time.monotonic(), omega=np.array([2.0, 0, 0]), thrust=0.6)
    stream(veh, sp)
    veh.modes.set_mode("OFFBOARD", "test")
    steps = 0
    while veh.armed and steps < 250:
        step(veh, 0.004)
        steps += 1
    assert not veh.armed
    assert any("failure detector: roll" in e for _, e in veh.events)
    # Past 60 deg of roll for FD_FAIL_R_TTRI (0.3 s) at 2 rad/s: disarmed before upside down.
    assert 60.0 < math.degrees(tilt_of(veh.plant.R)) < 120.0


def test_hard_ground_contact_disarms():
    veh = vehicle(airborne=True, position=(0.0, 0.0, 3.0))
    veh.modes.set_armed(True, "test")
    sp = Setpoint(kind="rates", received=time.monotonic(), thrust=0.0)  # motors to idle: it falls
    stream(veh, sp)
    veh.modes.set_mode("OFFBOARD", "test")
    step(veh, 1.5)
    assert veh.on_ground and not veh.armed
    assert any(e.startswith("hard ground contact at 7.") for _, e in veh.events)
    assert any("crash: hard ground contact" in e for _, e in veh.events)


def test_land_detector_disarms_after_landing_in_any_mode():
    # Offboard at slightly below hover thrust: it settles onto the ground and stays in OFFBOARD.
    veh = vehicle(airborne=True, position=(0.0, 0.0, 0.3))
    sp = Setpoint(kind="rates", received=time.monotonic(), thrust=0.45)
    stream(veh, sp)
    veh.modes.set_mode("OFFBOARD", "test")
    for _ in range(40):
        sp.received = time.monotonic()
        step(veh, 0.1)
    assert veh.on_ground and not veh.armed
    assert any("disarmed (landed)" in e for _, e in veh.events)
    assert not any("hard ground contact" in e for _, e in veh.events)


def test_armed_on_the_pad_is_not_disarmed_by_the_land_detector():
    veh = vehicle()
    veh.modes.request_arm(True, force=False)
    veh.on_armed()
    step(veh, 3.0)
    assert veh.armed and veh.on_ground


def test_snapshot_reports_the_clock():
    veh = vehicle()
    s = veh.snapshot()
    assert s["slipped_s"] == 0.0 and s["max_burst"] == 0
    assert "SIMULATOR" in SIM_LABEL


def test_commands_with_nan_parameters_are_answered_not_crashed():
    # MAVSDK leaves unused COMMAND_LONG parameters NaN; each must still get its ack.
    from service.sim.commands import MessageHandler

    veh = vehicle(airborne=True)
    acks: list[tuple[int, int]] = []
    veh.encoder.ack = lambda msg, cmd, result: acks.append((cmd, result))  # no socket here
    handler = MessageHandler(veh)
    nan = math.nan
    flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for cmd, params in [
        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, nan)),
        (mavlink.MAV_CMD_DO_SET_MODE, (flag, 4, nan)),
        (mavlink.MAV_CMD_REQUEST_MESSAGE, (nan,)),
        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0, nan)),
    ]:
        p = list(params) + [nan] * (7 - len(params))
        handler.handle(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
    assert [c for c, _ in acks] == [
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
        mavlink.MAV_CMD_DO_SET_MODE,
        mavlink.MAV_CMD_REQUEST_MESSAGE,
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
    ]
    assert acks[-1][1] == mavlink.MAV_RESULT_DENIED  # disarm in air, not forced
    assert veh.armed
