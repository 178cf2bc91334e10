"""Rotation representations in plain numpy: quaternion, matrix and Euler conversions, for the
numeric paths (references, the simulator, the wire, the dashboard). Quaternions are [w, x, y, z]
(Hamilton). SO(3)'s Exp and Log are not here: they are the group's own, generated from
service/compiler/lie.py (`service.manifolds.exp_so3` and friends).
"""

from __future__ import annotations

import math

import numpy as np

_EPS = 1e-8


def hat(w: np.ndarray) -> np.ndarray:
    """[w]x: the skew matrix with hat(w) @ x == cross(w, x) (any 3-sequence)."""
    x, y, z = w
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_to_matrix(q: list[float] | np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] -> rotation matrix."""
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> list[float]:
    """Rotation matrix -> unit quaternion [w, x, y, z] with w >= 0 (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[0] < 0.0 else 1.0
    return [sign * c / n for c in q]


def matrices_to_quats(R: np.ndarray) -> np.ndarray:
    """Stack of rotation matrices (n, 3, 3) -> unit quaternions (n, 4) [w, x, y, z], w >= 0."""
    return entries_to_quats(R.reshape(-1, 9).T)


# the quaternion's components per Shepperd branch (w, x, y or z largest) as rows of
# entries_to_quats' candidates: 1 + tr, R21 - R12, R02 - R20, R10 - R01, 1 + 2 R00 - tr,
# R01 + R10, R02 + R20, 1 + 2 R11 - tr, R12 + R21, 1 + 2 R22 - tr
_BRANCH = np.array([[0, 1, 2, 3], [1, 4, 5, 6], [2, 5, 7, 8], [3, 6, 8, 9]])


def entries_to_quats(R: np.ndarray) -> np.ndarray:
    """matrices_to_quats from the entries R[i, j] as rows i*3+j (9 x n), the form the
    manifolds' kernel columns permute to: the largest of 4w², 4x², 4y², 4z² picks the
    best-conditioned branch (Shepperd), each candidate computed once and gathered in one index
    (the Solution's wire form, every tick)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    tr = r00 + r11 + r22
    branch = np.argmax(np.array([tr, r00, r11, r22]), axis=0)
    if not branch.any():  # w largest everywhere (every rotation under 120°): its branch alone
        q = np.empty((R.shape[1], 4))
        np.add(1, tr, out=q[:, 0])
        np.subtract(r21, r12, out=q[:, 1])
        np.subtract(r02, r20, out=q[:, 2])
        np.subtract(r10, r01, out=q[:, 3])
        return _unit_w_positive(q)
    v = np.empty((10, R.shape[1]))
    np.add(1, tr, out=v[0])
    np.subtract(r21, r12, out=v[1])
    np.subtract(r02, r20, out=v[2])
    np.subtract(r10, r01, out=v[3])
    np.subtract(1 + 2 * r00, tr, out=v[4])
    np.add(r01, r10, out=v[5])
    np.add(r02, r20, out=v[6])
    np.subtract(1 + 2 * r11, tr, out=v[7])
    np.add(r12, r21, out=v[8])
    np.subtract(1 + 2 * r22, tr, out=v[9])
    return _unit_w_positive(v[_BRANCH[branch], np.arange(R.shape[1])[:, None]])


def _unit_w_positive(q: np.ndarray) -> np.ndarray:
    q /= np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q


def quat_normalize(q: list[float] | np.ndarray) -> np.ndarray:
    """q / |q|; ValueError for a zero or non-finite quaternion (it is no rotation)."""
    a = np.asarray(q, dtype=float).reshape(-1)
    n = float(np.linalg.norm(a))
    if a.shape != (4,) or not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"expected a non-zero finite quaternion [w, x, y, z], got {list(a)}")
    return a / n


def quat_multiply(a: list[float] | np.ndarray, b: list[float] | np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b: the rotation b first, then a (R(a ⊗ b) = R(a) R(b))."""
    aw, ax, ay, az = (float(c) for c in a)
    bw, bx, by, bz = (float(c) for c in b)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q: list[float] | np.ndarray) -> np.ndarray:
    """[w, -x, -y, -z]: the inverse rotation of a unit quaternion."""
    return np.array([q[0], -q[1], -q[2], -q[3]], dtype=float)


# --------------------------------------------------------------------- matrices and Euler angles


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """The nearest rotation matrix (polar decomposition via SVD), so drift cannot build up."""
    U, _, Vt = np.linalg.svd(R)
    M = U @ Vt
    if np.linalg.det(M) < 0:
        U[:, -1] = -U[:, -1]
        M = U @ Vt
    return M


def matrix_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX intrinsic, as MAVLink's ATTITUDE message) of R."""
    R = np.asarray(R, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), the inverse of matrix_to_euler."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def tilt_of(R: np.ndarray) -> float:
    """Angle between body z and world z, rad (0 level, pi upside down)."""
    return math.acos(max(-1.0, min(1.0, float(R[2, 2]))))
