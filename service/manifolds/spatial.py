"""The spatial groups: SO3 (wire: unit quaternion [w, x, y, z]) and SE3 (wire: [qw, qx, qy, qz,
x, y, z], tangent [ω, v]). Quaternion and matrix conversions are service.rotations'."""

from __future__ import annotations

import casadi as ca
import numpy as np

from service.compiler import lie
from service.compiler.expressions import GroupValue
from service.manifolds.base import Manifold, _cross
from service.manifolds.codecs import PoseCodec, QuaternionCodec


class SO3(Manifold):
    data = 9
    codec_type = QuaternionCodec
    gtsam_kind = "Rot3"

    def bracket(self, a, b, stack=np.array):
        return stack(_cross(a, b))

    def from_data(self, d):
        return np.array(d, dtype=float).reshape(3, 3, order="F")  # a copy: d may be a buffer

    def to_data_many(self, xs):
        return xs.transpose(0, 2, 1).reshape(-1, 9).T

    def identity(self):
        return np.eye(3)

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
    codec_type = PoseCodec
    gtsam_kind = "Pose3"

    def bracket(self, a, b, stack=np.array):  # [w, v]
        w = _cross(a[0:3], b[0:3])
        v = [x - y for x, y in zip(_cross(a[0:3], b[3:6]), _cross(b[0:3], a[3:6]), strict=True)]
        return stack(w + v)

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
