"""What the simulated vehicle sends: PX4-style heartbeat, telemetry and replies, in NED/FRD.

The vehicle lives in ENU/FLU; `ned_state` converts once per message burst, here at the MAVLink
edge only, as PX4 speaks NED/FRD.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from service.frames import enu_to_ned, flu_to_frd, quat_ned_frd_to_enu_flu
from service.rotations import matrix_to_euler, matrix_to_quat, quat_to_matrix
from service.sim.autopilot import px4_custom_mode
from service.sim.link import UdpLink
from service.sim.params import Params
from service.sim.plant import QuadrotorPlant

EARTH_RADIUS = 6_378_137.0
# PX4 SITL's default home (Zurich), so QGroundControl shows a familiar map.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)


@dataclass
class NedState:
    """The true state as PX4 would report it: NED position/velocity, FRD rates, q NED<-FRD."""

    pos: list[float]
    vel: list[float]
    q: list[float]
    rates: list[float]
    acc: list[float]  # specific force, FRD m/s^2 (what an accelerometer reads)


def ned_state(plant: QuadrotorPlant, thrust_n: float, on_ground: bool) -> NedState:
    q_enu = matrix_to_quat(plant.R)
    drag = plant.D @ plant.R.T @ plant.v / plant.mass
    f_body = np.array([0.0, 0.0, thrust_n / plant.mass]) - drag
    if on_ground:
        f_body = plant.R.T @ np.array([0.0, 0.0, plant.gravity])
    return NedState(
        pos=enu_to_ned(plant.p),
        vel=enu_to_ned(plant.v),
        # The attitude of body FRD in NED; the conversion is its own inverse.
        q=quat_ned_frd_to_enu_flu(q_enu),
        rates=flu_to_frd(plant.omega),
        acc=flu_to_frd(f_body),
    )


def landed_state(on_ground: bool, mode: str) -> int:
    """EXTENDED_SYS_STATE's MAV_LANDED_STATE, as PX4's land detector reports it."""
    if on_ground:
        return mavlink.MAV_LANDED_STATE_ON_GROUND
    if mode == "LAND":
        return mavlink.MAV_LANDED_STATE_LANDING
    if mode == "TAKEOFF":
        return mavlink.MAV_LANDED_STATE_TAKEOFF
    return mavlink.MAV_LANDED_STATE_IN_AIR


class Encoder:
    """Builds and sends the vehicle's MAVLink messages over `link`."""

    def __init__(self, link: UdpLink, home: tuple[float, float, float]) -> None:
        self.link = link
        self.home = home
        self.mav_type = mavlink.MAV_TYPE_QUADROTOR  # a ground vehicle says MAV_TYPE_GROUND_ROVER
        self.home_enu = np.zeros(3)  # the local position of home (set when arming)
        self.boot = time.monotonic()

    def time_ms(self) -> int:
        return int((time.monotonic() - self.boot) * 1000) & 0xFFFFFFFF

    def global_of(self, pos_ned: Sequence[float]) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self.home
        # Home is where the vehicle started; the local frame is the problem's world frame.
        north = pos_ned[0] - self.home_enu[1]
        east = pos_ned[1] - self.home_enu[0]
        lat = lat0 + math.degrees(north / EARTH_RADIUS)
        lon = lon0 + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - pos_ned[2]

    def heartbeat(self, mode: str, armed: bool) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if mode in ("HOLD", "LAND", "TAKEOFF", "RTL"):
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif mode == "OFFBOARD":
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
        self.link.send(
            self.link.mav.heartbeat_encode(
                self.mav_type,
                mavlink.MAV_AUTOPILOT_PX4,
                base,
                px4_custom_mode(mode),
                status,
            )
        )

    def fast(self, s: NedState) -> None:
        """The 50 Hz streams: attitude, local and global position, IMU."""
        t_ms = self.time_ms()
        R_ned = quat_to_matrix(s.q)
        roll, pitch, yaw = matrix_to_euler(R_ned)
        m, send = self.link.mav, self.link.send
        send(m.attitude_quaternion_encode(t_ms, *s.q, *s.rates))
        send(m.attitude_encode(t_ms, roll, pitch, yaw, *s.rates))
        send(m.local_position_ned_encode(t_ms, *s.pos, *s.vel))
        lat, lon, alt = self.global_of(s.pos)
        hdg = int(math.degrees(yaw) % 360 * 100)
        vel_cm = (int(round(x * 100)) for x in s.vel)
        send(
            m.global_position_int_encode(
                t_ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(-s.pos[2] * 1000),
                *vel_cm, hdg,
            )
        )  # fmt: skip
        mag = R_ned.T @ np.array([0.21, 0.01, 0.42])  # gauss, roughly Zurich's field
        pressure = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
        send(
            m.highres_imu_encode(
                t_ms * 1000, *s.acc, *s.rates, *mag, pressure, 0.0, alt, 20.0, 0x1FFF
            )
        )

    def slow(self, s: NedState, landed_state: int) -> None:
        """The 5 Hz streams: system status, landed state, GPS, battery, home."""
        m, send = self.link.mav, self.link.send
        send(m.sys_status_encode(SENSORS, SENSORS, SENSORS, 200, 16200, 500, 90, 0, 0, 0, 0, 0, 0))
        send(m.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_MC, landed_state))
        lat, lon, alt = self.global_of(s.pos)
        speed = int(math.hypot(s.vel[0], s.vel[1]) * 100)
        send(
            m.gps_raw_int_encode(
                self.time_ms() * 1000, 3, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                80, 120, speed, 0, 12,
            )
        )  # fmt: skip
        send(
            m.battery_status_encode(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
                [4050] * 4 + [65535] * 6, 500, -1, -1, 90,
            )
        )  # fmt: skip
        self.home_position()

    def home_position(self) -> None:
        home_ned = enu_to_ned(self.home_enu)
        lat, lon, alt = self.global_of(home_ned)
        self.link.send(
            self.link.mav.home_position_encode(
                int(lat * 1e7), int(lon * 1e7), int(alt * 1000), *home_ned,
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            )
        )  # fmt: skip

    def autopilot_version(self) -> None:
        self.link.send(
            self.link.mav.autopilot_version_encode(
                CAPABILITIES,
                (1 << 24) | (15 << 16) | (0 << 8) | 255,  # reports as PX4 v1.15.0 (release)
                0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x6772_6170_686D_7063,  # "graphmpc"
            )
        )  # fmt: skip

    def ack(self, msg: mavlink.MAVLink_message, command: int, result: int) -> None:
        self.link.send(
            self.link.mav.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def param_value(self, params: Params, name: str) -> None:
        names = params.names()
        self.link.send(
            self.link.mav.param_value_encode(
                name.encode(),
                params.wire_value(name),
                params.mav_type(name),
                len(names),
                names.index(name),
            )
        )

    def statustext(self, severity: int, text: str) -> None:
        self.link.send(self.link.mav.statustext_encode(severity, text[:50].encode()))
