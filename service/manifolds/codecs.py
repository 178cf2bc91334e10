"""Each group's wire form (JSON numbers, `schemas.manifolds`) to and from its numpy point: the
adapter between the contract and the group, apart from the group's math.

R<n>, SO2 and SE2 are their own flat wire values; SO3 travels as a unit quaternion [w, x, y, z]
(w >= 0), SE3 as [qw, qx, qy, qz, x, y, z]. Conversions between quaternion and matrix are
service.rotations'.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from service.rotations import entries_to_quats, matrix_to_quat, quat_to_matrix

if TYPE_CHECKING:
    from service.manifolds.base import Manifold

# SO3's kernel column is R ravelled column-major (row i + 3 j is R[i, j]); the quaternion code
# reads the entries R[i, j] as rows i*3 + j
_ROW_MAJOR = [0, 3, 6, 1, 4, 7, 2, 5, 8]


class Codec:
    """A group's wire form; the default encodes every point on its own."""

    def __init__(self, group: Manifold):
        self.group = group

    def decode(self, w) -> np.ndarray:
        """A wire value (validated by ManifoldSpec.check_wire) -> the point."""
        return np.asarray(w, dtype=float).copy()

    def encode(self, x: np.ndarray) -> list[float]:
        return [float(v) for v in np.ravel(x)]

    def encode_many(self, xs) -> list[list[float]]:
        """Many points at once (a Solution's column: this runs every tick)."""
        return [self.encode(x) for x in xs]

    def encode_columns(self, data: np.ndarray) -> list[list[float]]:
        """Kernel columns (data x n) -> n wire values."""
        return [self.encode(self.group.from_data(data[:, j])) for j in range(data.shape[1])]


class FlatCodec(Codec):
    """R<n>, SO2, SE2: the point, its kernel column and its wire value are one flat array."""

    def encode_many(self, xs):
        return np.asarray(xs, dtype=float).reshape(len(xs), -1).tolist()

    def encode_columns(self, data):
        return data.T.tolist()


class QuaternionCodec(Codec):
    """SO3: a rotation matrix on the wire as its unit quaternion."""

    def decode(self, w):
        return quat_to_matrix(w)

    def encode(self, x):
        return matrix_to_quat(x)

    def encode_many(self, xs):
        # row i*3 + j: R[i, j] of every point
        return entries_to_quats(np.asarray(xs, dtype=float).reshape(-1, 9).T).tolist()

    def encode_columns(self, data):
        return entries_to_quats(data[_ROW_MAJOR]).tolist()


class PoseCodec(Codec):
    """SE3: a 4x4 homogeneous matrix on the wire as [quaternion, translation]."""

    def decode(self, w):
        X = np.eye(4)
        X[:3, :3] = quat_to_matrix(w[:4])
        X[:3, 3] = w[4:7]
        return X

    def encode(self, x):
        return matrix_to_quat(x[:3, :3]) + [float(v) for v in x[:3, 3]]
