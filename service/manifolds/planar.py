"""The planar groups: SO2 (a heading θ) and SE2 (a pose [x, y, θ], tangent [vx, vy, ω])."""

from __future__ import annotations

import casadi as ca
import numpy as np

from service.compiler import lie
from service.compiler.expressions import GroupValue
from service.manifolds.base import Manifold


class SO2(Manifold):
    data = 1
    gtsam_kind = "Rot2"

    def sym_canonical(self, d):
        return ca.atan2(ca.sin(d), ca.cos(d))

    def value(self, d):
        return GroupValue("SO2", R=lie.rot2(d[0]), theta=d[0])

    def chart(self, d, delta):
        return self.value(d + delta)

    def sym_retract(self, x, delta):
        return GroupValue("SO2", R=lie.rot2(x.theta + delta[0]), theta=x.theta + delta[0])

    def sym_local(self, a, b):
        dth = b.theta - a.theta
        return ca.atan2(ca.sin(dth), ca.cos(dth))

    def sym_data(self, x):
        return x.theta


class SE2(Manifold):
    data = 3
    gtsam_kind = "Pose2"

    def bracket(self, a, b, stack=np.array):  # [vx, vy, w]
        return stack([-a[2] * b[1] + b[2] * a[1], a[2] * b[0] - b[2] * a[0], 0.0 * a[0]])

    def identity(self):
        return np.zeros(3)

    def sym_canonical(self, d):
        return ca.vertcat(d[0:2], ca.atan2(ca.sin(d[2]), ca.cos(d[2])))

    def value(self, d):
        return GroupValue("SE2", R=lie.rot2(d[2]), t=d[0:2], theta=d[2])

    def chart(self, d, delta):
        # X ⊞ δ = (t + R δt, θ + δθ) to first order
        t = d[0:2] + ca.mtimes(lie.rot2(d[2]), delta[0:2])
        th = d[2] + delta[2]
        return GroupValue("SE2", R=lie.rot2(th), t=t, theta=th)

    def sym_retract(self, x, delta):
        dth, dt = lie.exp_se2(delta)
        th = x.theta + dth
        return GroupValue("SE2", R=lie.rot2(th), t=x.t + ca.mtimes(x.R, dt), theta=th)

    def sym_local(self, a, b):
        dth = b.theta - a.theta
        return lie.log_se2(dth, ca.mtimes(a.R.T, b.t - a.t))

    def sym_data(self, x):
        return ca.vertcat(x.t, x.theta)

    def sym_translation(self, x):
        return x.t

    def sym_translation_rate(self, x, xi):
        return ca.mtimes(x.R, xi[0:2])
