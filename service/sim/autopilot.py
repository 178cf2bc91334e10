"""The simulated vehicle's own flight controller: PX4 custom modes and the position/attitude
loops that fly HOLD, LAND and TAKEOFF (PX4 flies those itself, without an offboard computer).

Everything here works in the plant's frames (world ENU, body FLU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.manifolds import log_so3, manifold

# PX4's custom_mode packs main mode in bits 16..23 and sub mode in bits 24..31
# (px4_custom_mode.h); MAVSDK decodes flight modes from exactly this.
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "READY": (4, 1),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),  # AUTO.LOITER
    "MISSION": (4, 4),
    "RTL": (4, 5),
    "LAND": (4, 6),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
# What this simulator can fly; the rest need RC or missions it does not have.
SUPPORTED_MODES = ("HOLD", "OFFBOARD", "LAND", "TAKEOFF", "POSCTL")


def px4_custom_mode(name: str) -> int:
    main, sub = PX4_MODES[name]
    return (main << 16) | (sub << 24)


def px4_mode_name(main: int, sub: int = 0) -> str | None:
    """Name of (main, sub); AUTO modes need the sub mode, the others ignore it."""
    for name, (m, s) in PX4_MODES.items():
        if m == main and (m != 4 or s == sub):
            return name
    return None


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~90 us per call (axis handling); this runs at the simulator's rate.
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def yaw_of(R: np.ndarray) -> float:
    """Heading of body x projected on the horizontal plane (ENU, from east, counter-clockwise)."""
    return math.atan2(R[1, 0], R[0, 0])


@dataclass
class PositionControllerGains:
    kp_pos: float = 1.2  # 1/s: position error -> velocity setpoint
    kp_vel: float = 3.0  # 1/s: velocity error -> acceleration
    max_speed_xy: float = 3.0  # m/s
    max_speed_z: float = 1.5  # m/s
    max_tilt: float = math.radians(35.0)
    kp_att: float = 6.0  # 1/s: attitude error -> body rate
    max_rate: float = 3.0  # rad/s


class PositionController:
    """Cascaded P position / P velocity / P attitude loops producing body rates and thrust.

    It is deliberately simple: it only has to hold, climb and descend believably.
    """

    def __init__(
        self, mass: float, gravity: float, gains: PositionControllerGains | None = None
    ) -> None:
        self.mass = mass
        self.gravity = gravity
        self.gains = gains or PositionControllerGains()
        manifold("SO3").warm()  # its Log runs in the physics loop: built before it starts

    def __call__(
        self,
        R: np.ndarray,
        p: np.ndarray,
        v: np.ndarray,
        p_sp: np.ndarray | None,
        yaw_sp: float,
        v_ff: np.ndarray | None = None,
    ) -> tuple[np.ndarray, float]:
        """Body rates (FLU rad/s) and thrust (N). p_sp None: pure velocity control on v_ff."""
        g = self.gains
        v_sp = np.zeros(3) if v_ff is None else np.array(v_ff, dtype=float)
        if p_sp is not None:
            v_sp = v_sp + g.kp_pos * (p_sp - p)
        xy = float(np.linalg.norm(v_sp[:2]))
        if xy > g.max_speed_xy:
            v_sp[:2] *= g.max_speed_xy / xy
        v_sp[2] = float(np.clip(v_sp[2], -g.max_speed_z, g.max_speed_z))
        a = g.kp_vel * (v_sp - v)
        # Limit the tilt the horizontal acceleration asks for (as MPC_TILTMAX_AIR does).
        az = max(a[2] + self.gravity, 0.3 * self.gravity)
        a_xy_max = az * math.tan(g.max_tilt)
        a_xy = float(np.linalg.norm(a[:2]))
        if a_xy > a_xy_max:
            a[:2] *= a_xy_max / a_xy
        f = np.array([a[0], a[1], az])
        z_des = f / np.linalg.norm(f)
        x_c = np.array([math.cos(yaw_sp), math.sin(yaw_sp), 0.0])
        y_des = _cross(z_des, x_c)
        y_des /= np.linalg.norm(y_des)
        x_des = _cross(y_des, z_des)
        R_des = np.column_stack([x_des, y_des, z_des])
        omega = np.clip(g.kp_att * log_so3(R.T @ R_des), -g.max_rate, g.max_rate)
        # Only the thrust component along the current body z accelerates the vehicle usefully.
        thrust = self.mass * float(f @ R[:, 2])
        return omega, max(0.0, thrust)
