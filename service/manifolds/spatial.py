"""The spatial groups: SO3 (wire: unit quaternion [w, x, y, z]) and SE3 (wire: [qw, qx, qy, qz,
x, y, z], tangent [ω, v]). Quaternion and matrix conversions are service.rotations'."""

from __future__ import annotations

import casadi as ca
import gtsam
import numpy as np

from service.compiler import lie
from service.compiler.expressions import GroupValue
from service.manifolds.base import Manifold, _cross
from service.rotations import (
    exp_so3,
    exp_so3_n,
    log_so3,
    log_so3_n,
    matrix_to_quat,
    quat_to_matrix,
)

# the quaternion's components per Shepperd branch (w, x, y or z largest) as rows of _quats'
# candidates: 1 + tr, R21 - R12, R02 - R20, R10 - R01, 1 + 2 R00 - tr, R01 + R10, R02 + R20,
# 1 + 2 R11 - tr, R12 + R21, 1 + 2 R22 - tr
_BRANCH = np.array([[0, 1, 2, 3], [1, 4, 5, 6], [2, 5, 7, 8], [3, 6, 8, 9]])


def _quats(R: np.ndarray) -> np.ndarray:
    """service.rotations.matrices_to_quats, bit for bit, from the entries R[i, j] as rows
    i*3+j (9 x n): the same candidates and branch, each computed once and gathered in one
    index instead of stacked four times over (the Solution's wire form, every tick)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    tr = r00 + r11 + r22
    branch = np.argmax(np.array([tr, r00, r11, r22]), axis=0)
    if not branch.any():  # w largest everywhere (every rotation under 120°): its branch alone
        q = np.empty((R.shape[1], 4))
        np.add(1, tr, out=q[:, 0])
        np.subtract(r21, r12, out=q[:, 1])
        np.subtract(r02, r20, out=q[:, 2])
        np.subtract(r10, r01, out=q[:, 3])
        return _unit(q)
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
    return _unit(v[_BRANCH[branch], np.arange(R.shape[1])[:, None]])


def _unit(q: np.ndarray) -> np.ndarray:
    """matrices_to_quats' last steps: unit norm, w >= 0."""
    q /= np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q


class SO3(Manifold):
    data = 9

    def bracket(self, a, b, stack=np.array):
        return stack(_cross(a, b))

    def from_wire(self, w):
        return quat_to_matrix(w)

    def to_wire(self, x):
        return matrix_to_quat(x)

    def to_wire_many(self, xs):
        # row i*3 + j: R[i, j] of every point
        return _quats(np.asarray(xs, dtype=float).reshape(-1, 9).T).tolist()

    def coordinates(self, data):
        return log_so3_n(data.T.reshape(-1, 3, 3).transpose(0, 2, 1))

    def retract_data(self, data, delta, out):
        R = data.T.reshape(-1, 3, 3).transpose(0, 2, 1)
        out[...] = (R @ exp_so3_n(delta)).transpose(0, 2, 1).reshape(-1, 9).T

    def data_to_wire(self, data):
        # column j is R ravelled column-major: row i + 3 j of data is R[i, j]
        return _quats(data[[0, 3, 6, 1, 4, 7, 2, 5, 8]]).tolist()

    def from_data(self, d):
        return np.array(d, dtype=float).reshape(3, 3, order="F")  # a copy: d may be a buffer

    def to_data_many(self, xs):
        return xs.transpose(0, 2, 1).reshape(-1, 9).T

    def identity(self):
        return np.eye(3)

    def to_gtsam(self, x):
        return gtsam.Rot3(np.asarray(x, dtype=float))

    def at(self, values, key):
        return values.atRot3(key)

    def from_gtsam(self, value):
        return value.matrix()

    def prior(self, key, x, noise):
        return gtsam.PriorFactorRot3(key, self.to_gtsam(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            out[:, j] = values.atRot3(key).matrix().ravel(order="F")

    def retract(self, x, delta):
        return x @ exp_so3(np.asarray(delta, dtype=float))

    def local(self, a, b):
        return log_so3(a.T @ b)

    def value(self, d):
        return GroupValue("SO3", R=ca.reshape(d, 3, 3))

    def chart(self, d, delta):
        R = ca.reshape(d, 3, 3)
        return GroupValue("SO3", R=R + ca.mtimes(R, ca.skew(delta)))

    def sym_retract(self, x, delta):
        return GroupValue("SO3", R=ca.mtimes(x.R, lie.exp_so3(delta)))

    def sym_local(self, a, b):
        return lie.log_so3(ca.mtimes(a.R.T, b.R))

    def sym_data(self, x):
        return ca.reshape(x.R, 9, 1)


class SE3(Manifold):
    data = 12

    def bracket(self, a, b, stack=np.array):  # [w, v]
        w = _cross(a[0:3], b[0:3])
        v = [x - y for x, y in zip(_cross(a[0:3], b[3:6]), _cross(b[0:3], a[3:6]), strict=True)]
        return stack(w + v)

    def from_wire(self, w):
        X = np.eye(4)
        X[:3, :3] = quat_to_matrix(w[:4])
        X[:3, 3] = w[4:7]
        return X

    def to_wire(self, x):
        return matrix_to_quat(x[:3, :3]) + [float(v) for v in x[:3, 3]]

    def to_data(self, x):
        return np.concatenate([x[:3, :3].ravel(order="F"), x[:3, 3]])

    def to_data_many(self, xs):
        n = xs.shape[0]
        return np.concatenate([xs[:, :3, :3].transpose(0, 2, 1).reshape(n, 9), xs[:, :3, 3]], 1).T

    def from_data(self, d):
        X = np.eye(4)
        X[:3, :3] = np.asarray(d[:9], dtype=float).reshape(3, 3, order="F")
        X[:3, 3] = d[9:12]
        return X

    def identity(self):
        return np.eye(4)

    def to_gtsam(self, x):
        return gtsam.Pose3(np.asarray(x, dtype=float))

    def at(self, values, key):
        return values.atPose3(key)

    def from_gtsam(self, value):
        return value.matrix()

    def prior(self, key, x, noise):
        return gtsam.PriorFactorPose3(key, self.to_gtsam(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            out[:, j] = self.to_data(values.atPose3(key).matrix())

    def retract(self, x, delta):
        return self.to_gtsam(x).retract(np.asarray(delta, dtype=float)).matrix()

    def local(self, a, b):
        return np.asarray(self.to_gtsam(a).localCoordinates(self.to_gtsam(b)))

    def value(self, d):
        return GroupValue("SE3", R=ca.reshape(d[0:9], 3, 3), t=d[9:12])

    def chart(self, d, delta):
        R = ca.reshape(d[0:9], 3, 3)
        return GroupValue(
            "SE3", R=R + ca.mtimes(R, ca.skew(delta[0:3])), t=d[9:12] + ca.mtimes(R, delta[3:6])
        )

    def sym_retract(self, x, delta):
        dR, dt = lie.exp_se3(delta)
        return GroupValue("SE3", R=ca.mtimes(x.R, dR), t=x.t + ca.mtimes(x.R, dt))

    def sym_local(self, a, b):
        return lie.log_se3(ca.mtimes(a.R.T, b.R), ca.mtimes(a.R.T, b.t - a.t))

    def sym_data(self, x):
        return ca.vertcat(ca.reshape(x.R, 9, 1), x.t)

    def sym_translation(self, x):
        return x.t

    def sym_translation_rate(self, x, xi):
        return ca.mtimes(x.R, xi[3:6])
