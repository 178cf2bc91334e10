"""Offboard setpoints as PX4 receives them, decoded from MAVLink into the plant's frames.

SET_ATTITUDE_TARGET carries FRD body rates and/or a NED<-FRD attitude quaternion with a 0..1
thrust (MAVSDK's offboard set_attitude_rate and set_attitude); SET_POSITION_TARGET_LOCAL_NED a
NED position and/or velocity. Internally everything is ENU/FLU. Non-finite setpoints are dropped,
as PX4 drops them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from service.frames import frd_to_flu, ned_to_enu, quat_ned_frd_to_enu_flu
from service.rotations import quat_normalize, quat_to_matrix

# SET_ATTITUDE_TARGET type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK)
IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE = 1, 2, 4
IGNORE_THRUST, IGNORE_ATTITUDE = 64, 128


@dataclass
class Setpoint:
    """The latest offboard setpoint, already in ENU/FLU."""

    kind: str  # "rates" | "attitude" | "position" | "velocity_body"
    received: float  # monotonic s
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust: float = 0.0  # normalised 0..1
    R: np.ndarray | None = None
    p: np.ndarray | None = None
    v: np.ndarray | None = None
    yaw: float | None = None
    yaw_rate: float | None = None  # velocity_body: FLU rad/s (counter-clockwise from above)


def decode_attitude_target(
    msg: mavlink.MAVLink_message, now: float
) -> tuple[Setpoint, tuple] | None:
    """(setpoint, content key) of a SET_ATTITUDE_TARGET, or None if PX4 would drop it."""
    mask = msg.type_mask
    rates_frd = [
        0.0 if mask & IGNORE_ROLL_RATE else msg.body_roll_rate,
        0.0 if mask & IGNORE_PITCH_RATE else msg.body_pitch_rate,
        0.0 if mask & IGNORE_YAW_RATE else msg.body_yaw_rate,
    ]
    thrust = 0.0 if mask & IGNORE_THRUST else float(msg.thrust)
    if not all(math.isfinite(x) for x in (*rates_frd, thrust)):
        return None
    sp = Setpoint(kind="rates", received=now, omega=np.array(frd_to_flu(rates_frd)))
    sp.thrust = float(np.clip(thrust, 0.0, 1.0))
    if not mask & IGNORE_ATTITUDE:
        try:
            q_ned = quat_normalize(msg.q)
        except ValueError:
            return None  # a zero or non-finite quaternion is no attitude
        sp.kind = "attitude"
        sp.R = quat_to_matrix(quat_ned_frd_to_enu_flu(q_ned))
    return sp, (tuple(rates_frd), sp.thrust, tuple(msg.q), mask)


def decode_position_target(
    msg: mavlink.MAVLink_message, now: float
) -> tuple[Setpoint, tuple] | None:
    """(setpoint, content key) of a SET_POSITION_TARGET_LOCAL_NED, or None if unusable.
    In a body frame (MAVSDK's set_velocity_body: BODY_NED) it is a body velocity (FRD) and a
    yaw rate, the rover and boat offboard input; decoded as kind velocity_body, FLU."""
    if msg.coordinate_frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_FRD):
        vel = [msg.vx, msg.vy, msg.vz]
        if msg.type_mask & 0b111000 or not all(math.isfinite(x) for x in (*vel, msg.yaw_rate)):
            return None
        sp = Setpoint(kind="velocity_body", received=now, v=np.array(frd_to_flu(vel)))
        sp.yaw_rate = 0.0 if msg.type_mask & 2048 else -float(msg.yaw_rate)
        return sp, (msg.coordinate_frame, *vel, msg.yaw_rate, msg.type_mask)
    if msg.coordinate_frame not in (
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    ):
        return None
    mask = msg.type_mask
    sp = Setpoint(kind="position", received=now)
    pos, vel = [msg.x, msg.y, msg.z], [msg.vx, msg.vy, msg.vz]
    if not mask & 0b111 and all(math.isfinite(x) for x in pos):
        sp.p = np.array(ned_to_enu(pos))
    if not mask & 0b111000 and all(math.isfinite(x) for x in vel):
        sp.v = np.array(ned_to_enu(vel))
    if not mask & 1024 and math.isfinite(msg.yaw):
        sp.yaw = math.pi / 2 - msg.yaw
    if sp.p is None and sp.v is None:
        return None
    return sp, (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.yaw, mask)
