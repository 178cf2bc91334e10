"""PX4's frames (world NED, body FRD) to the solver's (world ENU, body FLU) and back.

Every conversion is its own inverse: NED<->ENU swaps x and y and negates z, FRD<->FLU negates y
and z. An attitude R maps body vectors to world vectors, so R_enu_flu = P R_ned_frd F with P the
NED<->ENU matrix and F the FRD<->FLU matrix; both are 180-degree rotations, which is why the same
holds for quaternions as q_P ⊗ q ⊗ q_F.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

_S = math.sqrt(0.5)
# 180 degrees about (1, 1, 0)/sqrt(2): maps ENU to NED and NED to ENU.
_Q_WORLD = (0.0, _S, _S, 0.0)
# 180 degrees about x: maps FLU to FRD and FRD to FLU.
_Q_BODY = (0.0, 1.0, 0.0, 0.0)


def ned_to_enu(v: Sequence[float]) -> list[float]:
    """A world vector (position, velocity, acceleration) from NED to ENU."""
    return [float(v[1]), float(v[0]), -float(v[2])]


def enu_to_ned(v: Sequence[float]) -> list[float]:
    return [float(v[1]), float(v[0]), -float(v[2])]


def frd_to_flu(v: Sequence[float]) -> list[float]:
    """A body vector (body rates, specific force) from FRD to FLU."""
    return [float(v[0]), -float(v[1]), -float(v[2])]


def flu_to_frd(v: Sequence[float]) -> list[float]:
    return [float(v[0]), -float(v[1]), -float(v[2])]


def _qmul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _canonical(q: Sequence[float]) -> list[float]:
    n = math.sqrt(sum(float(x) * float(x) for x in q))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a quaternion: {list(q)}")
    s = 1.0 / n if q[0] >= 0 else -1.0 / n
    return [float(x) * s for x in q]


def quat_ned_frd_to_enu_flu(q: Sequence[float]) -> list[float]:
    """Attitude [w, x, y, z] of body FRD in NED -> attitude of body FLU in ENU (w >= 0)."""
    return _canonical(_qmul(_qmul(_Q_WORLD, q), _Q_BODY))


def quat_enu_flu_to_ned_frd(q: Sequence[float]) -> list[float]:
    return _canonical(_qmul(_qmul(_Q_WORLD, q), _Q_BODY))


def yaw_enu_to_ned(yaw: float) -> float:
    """Heading: ENU yaw is from east counter-clockwise, NED yaw from north clockwise."""
    return math.remainder(math.pi / 2 - yaw, 2 * math.pi)


def yaw_ned_to_enu(yaw: float) -> float:
    return math.remainder(math.pi / 2 - yaw, 2 * math.pi)


def state_from_ned(
    position_ned: Sequence[float], velocity_ned: Sequence[float], q_ned_frd: Sequence[float]
) -> dict[str, list[float]]:
    """The solver's state {"R": quat wxyz (FLU in ENU), "p", "v" (ENU)} from PX4 telemetry."""
    return {
        "R": quat_ned_frd_to_enu_flu(q_ned_frd),
        "p": ned_to_enu(position_ned),
        "v": ned_to_enu(velocity_ned),
    }


def quat_to_yaw_ned(q: Sequence[float]) -> float:
    """Heading (rad, from north, clockwise) of an attitude of body FRD in NED."""
    w, x, y, z = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
