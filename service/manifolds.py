"""The state manifolds, one type each in one registry: R<n>, SO2, SE2, SO3, SE3.

Each type knows, on top of its contract half (`schemas.manifolds`: tangent dimension, wire form):
- its *point*, the numpy value references, rollouts and the plant hold (R<n>, SO2 and SE2 as
  flat arrays [.., theta], SO3 as a 3x3 matrix, SE3 as a 4x4 homogeneous matrix), and the flat
  column (`data`) the compiled kernels read;
- its gtsam value and prior factor;
- ⊞/⊟ numerically and symbolically. Every group's ⊞ is gtsam's retraction X ⊞ δ = X Exp(δ), ⊟
  is Log(X⁻¹ Y) (tests check both against gtsam). Tangent orders: SE2 [vx, vy, ω], SE3 [ω, v].

The compiler differentiates r(X ⊞ δ) at δ = 0. There only the first-order term of Exp matters,
so `chart` is X (I + δ^): the right-perturbation Jacobian, exactly, with no branch in the code.
"""

from __future__ import annotations

import functools

import casadi as ca
import gtsam
import numpy as np

from schemas.manifolds import ManifoldSpec, spec
from service.compiler import lie
from service.compiler.expressions import GroupValue
from service.rotations import (
    exp_so3,
    exp_so3_n,
    log_so3,
    log_so3_n,
    matrices_to_quats,
    matrix_to_quat,
    quat_to_matrix,
)


class Manifold:
    """Base: a manifold type; subclasses fill in the group-specific parts."""

    def __init__(self, s: ManifoldSpec):
        self.spec = s
        self.name = s.name
        self.dim = s.dim
        self.wire = s.wire

    data: int  # numbers in the kernel's column for one point

    def __repr__(self) -> str:
        return f"<manifold {self.name}>"

    # wire <-> point (the wire form is validated by schemas.manifolds.ManifoldSpec.check_wire)
    def from_wire(self, w) -> np.ndarray:
        return np.asarray(w, dtype=float).copy()

    def to_wire(self, x: np.ndarray) -> list[float]:
        return [float(v) for v in np.ravel(x)]

    def to_wire_many(self, xs: list[np.ndarray]) -> list[list[float]]:
        """Many points at once (a Solution's column: this runs every tick)."""
        return [self.to_wire(x) for x in xs]

    def data_to_wire(self, data: np.ndarray) -> list[list[float]]:
        """Kernel columns (data x n) -> n wire values."""
        return [self.to_wire(self.from_data(data[:, j])) for j in range(data.shape[1])]

    # point <-> kernel column
    def to_data(self, x: np.ndarray) -> np.ndarray:
        return np.ravel(x, order="F")

    def from_data(self, d: np.ndarray) -> np.ndarray:
        return np.asarray(d, dtype=float).copy()

    def identity(self) -> np.ndarray:
        return np.zeros(self.dim)

    # gtsam
    def to_gtsam(self, x: np.ndarray) -> object:
        return np.asarray(x, dtype=float)

    def at(self, values: gtsam.Values, key: int) -> object:
        return values.atVector(key)

    def from_gtsam(self, value: object) -> np.ndarray:
        return np.asarray(value, dtype=float)

    def prior(self, key: int, x: np.ndarray, noise) -> gtsam.NonlinearFactor:
        return gtsam.PriorFactorVector(key, np.asarray(x, dtype=float), noise)

    def read(self, values: gtsam.Values, keys: list[int], out: np.ndarray) -> None:
        """Write every key's point into the columns of `out` (data x len(keys))."""
        for j, key in enumerate(keys):
            out[:, j] = values.atVector(key)

    # numeric geometry
    def retract(self, x: np.ndarray, delta: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=float) + delta

    def coordinates(self, data: np.ndarray) -> np.ndarray:
        """Columns (data x n) -> (n x dim) tangent coordinates at the identity: Log(X), so that
        identity ⊞ Log(X) = X builds a Values in one gtsam call (`retract`)."""
        e = self.identity()
        return np.array([self.local(e, self.from_data(data[:, j])) for j in range(data.shape[1])])

    def bracket(self, a, b, stack=np.array):
        """The Lie bracket [a, b] of two tangent vectors, numpy or CasADi alike (`stack` builds
        the vector: np.array or a vertcat); None where the group is abelian (R<n>, SO2)."""
        return None

    def retract_data(self, data: np.ndarray, delta: np.ndarray, out: np.ndarray) -> None:
        """Columns (data x n) ⊞ tangents (n x dim) into `out`: a Gauss-Newton step without a
        round trip through gtsam's Values."""
        for j in range(data.shape[1]):
            out[:, j] = self.to_data(self.retract(self.from_data(data[:, j]), delta[j]))

    def local(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.asarray(b, dtype=float) - a

    # symbolic
    def value(self, d: ca.SX) -> ca.SX | GroupValue:
        """The expression language's value of a point given its kernel column `d`."""
        return d

    def chart(self, d: ca.SX, delta: ca.SX) -> ca.SX | GroupValue:
        """X ⊞ δ to first order in δ (exact for the Jacobian at δ = 0)."""
        return d + delta

    def sym_retract(self, x: ca.SX | GroupValue, delta: ca.SX) -> ca.SX | GroupValue:
        return x + delta

    def sym_local(self, a: ca.SX | GroupValue, b: ca.SX | GroupValue) -> ca.SX:
        return b - a

    def sym_data(self, x: ca.SX | GroupValue) -> ca.SX:
        return x

    def sym_translation(self, x: ca.SX | GroupValue) -> ca.SX:
        """The point's translation (a position component: R2/R3 itself, a pose's t)."""
        return x

    def sym_translation_rate(self, x: ca.SX | GroupValue, xi: ca.SX) -> ca.SX:
        """d/dt of the translation in the world frame, given the tangent velocity xi."""
        return xi


class Euclidean(Manifold):
    def __init__(self, s: ManifoldSpec):
        super().__init__(s)
        self.data = s.dim

    def data_to_wire(self, data):
        return data.T.tolist()

    def to_wire_many(self, xs):
        return np.asarray(xs, dtype=float).reshape(len(xs), -1).tolist()

    def retract_data(self, data, delta, out):
        np.add(data, delta.T, out=out)

    def coordinates(self, data):
        return data.T.copy()


class SO2(Manifold):
    data = 1

    def data_to_wire(self, data):
        return data.T.tolist()

    def to_gtsam(self, x):
        return gtsam.Rot2(float(np.ravel(x)[0]))

    def at(self, values, key):
        return values.atRot2(key)

    def from_gtsam(self, value):
        return np.array([value.theta()])

    def prior(self, key, x, noise):
        return gtsam.PriorFactorRot2(key, self.to_gtsam(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            out[0, j] = values.atRot2(key).theta()

    def retract(self, x, delta):
        return np.array([_wrap(float(np.ravel(x)[0]) + float(np.ravel(delta)[0]))])

    def local(self, a, b):
        return np.array([_wrap(float(np.ravel(b)[0]) - float(np.ravel(a)[0]))])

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

    def bracket(self, a, b, stack=np.array):  # [vx, vy, w]
        return stack([-a[2] * b[1] + b[2] * a[1], a[2] * b[0] - b[2] * a[0], 0.0 * a[0]])

    def data_to_wire(self, data):
        return data.T.tolist()

    def identity(self):
        return np.zeros(3)

    def to_gtsam(self, x):
        return gtsam.Pose2(*(float(v) for v in x))

    def at(self, values, key):
        return values.atPose2(key)

    def from_gtsam(self, value):
        return np.array([value.x(), value.y(), value.theta()])

    def prior(self, key, x, noise):
        return gtsam.PriorFactorPose2(key, self.to_gtsam(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            P = values.atPose2(key)
            out[0, j], out[1, j], out[2, j] = P.x(), P.y(), P.theta()

    def retract(self, x, delta):
        return self.from_gtsam(self.to_gtsam(x).retract(np.asarray(delta, dtype=float)))

    def local(self, a, b):
        return np.asarray(self.to_gtsam(a).localCoordinates(self.to_gtsam(b)))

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


class SO3(Manifold):
    data = 9

    def bracket(self, a, b, stack=np.array):
        return stack(_cross(a, b))

    def from_wire(self, w):
        return quat_to_matrix(w)

    def to_wire(self, x):
        return matrix_to_quat(x)

    def to_wire_many(self, xs):
        return matrices_to_quats(np.array(xs)).tolist()

    def coordinates(self, data):
        return log_so3_n(data.T.reshape(-1, 3, 3).transpose(0, 2, 1))

    def retract_data(self, data, delta, out):
        R = data.T.reshape(-1, 3, 3).transpose(0, 2, 1)
        out[...] = (R @ exp_so3_n(delta)).transpose(0, 2, 1).reshape(-1, 9).T

    def data_to_wire(self, data):
        # column j is R ravelled column-major: rows of data.T reshape to R^T
        return matrices_to_quats(data.T.reshape(-1, 3, 3).transpose(0, 2, 1)).tolist()

    def from_data(self, d):
        return np.array(d, dtype=float).reshape(3, 3, order="F")  # a copy: d may be a buffer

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


_TYPES: dict[str, type[Manifold]] = {"SO2": SO2, "SE2": SE2, "SO3": SO3, "SE3": SE3}


@functools.cache
def manifold(name: str) -> Manifold:
    """The registry: the manifold type for a name in the problem file (`R3`, `SE2`, ...)."""
    return _TYPES.get(name, Euclidean)(spec(name))


def _cross(a, b) -> list:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _wrap(a: float) -> float:
    return float(np.arctan2(np.sin(a), np.cos(a)))
