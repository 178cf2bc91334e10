"""The manifold base type (the Euclidean R<n> implementation) and the helpers the groups share.

Every group's ⊞ is gtsam's retraction X ⊞ δ = X Exp(δ), ⊟ is Log(X⁻¹ Y); the symbolic `chart`
is X (I + δ^), first order in δ, exact for the right-perturbation Jacobian at δ = 0.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from schemas.manifolds import ManifoldSpec
from service.compiler.expressions import GroupValue
from service.manifolds.codecs import Codec, FlatCodec
from service.manifolds.generated import GroupPaths
from service.manifolds.gtsam_forms import GtsamForm


class Manifold:
    """Base: a group (jaxlie's shape): its point and kernel column, its symbolic primitives
    (value, chart, sym_retract, sym_local, ...) and the numeric ⊞/⊟/Log compiled from them.
    Two adapters stand apart from the math: `codec` (the wire form) and `gtsam` (its gtsam
    value and prior); subclasses name theirs."""

    codec_type: type[Codec] = FlatCodec
    gtsam_kind = "Vector"  # its gtsam value's type (service/manifolds/gtsam_forms.py)

    def __init__(self, s: ManifoldSpec):
        self.spec = s
        self.name = s.name
        self.dim = s.dim
        self.wire = s.wire
        self.codec = self.codec_type(self)
        self.gtsam = GtsamForm(self, self.gtsam_kind)

    data: int  # numbers in the kernel's column for one point

    def __repr__(self) -> str:
        return f"<manifold {self.name}>"

    # point <-> kernel column
    def to_data(self, x: np.ndarray) -> np.ndarray:
        return np.ravel(x, order="F")

    def from_data(self, d: np.ndarray) -> np.ndarray:
        return np.asarray(d, dtype=float).copy()

    def to_data_many(self, xs: np.ndarray) -> np.ndarray:
        """A stack of points (n x the point's shape) -> kernel columns (data x n); flat points
        (R<n>, SO2, SE2) are their own column."""
        return xs.reshape(xs.shape[0], -1).T

    def identity(self) -> np.ndarray:
        return np.zeros(self.dim)

    # numeric geometry: the symbolic primitives below, compiled (service/manifolds/generated.py)
    @functools.cached_property
    def paths(self) -> GroupPaths:
        """The group's generated numeric ⊞, ⊟ and Log (one native library per group)."""
        return GroupPaths(self)

    def warm(self) -> None:
        """Build the numeric paths' library now: a real-time loop must not be the first caller
        (a cold build runs the C compiler)."""
        self.paths.build()

    def retract(self, x: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """X ⊞ δ = X Exp(δ) of a point."""
        return self.from_data(self.paths.retract(self.to_data(x), delta))

    def local(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """b ⊟ a = Log(a⁻¹ b) of two points."""
        return self.paths.local(self.to_data(a), self.to_data(b))

    def coordinates(self, data: np.ndarray) -> np.ndarray:
        """Columns (data x n) -> (n x dim) tangent coordinates at the identity: Log(X), so that
        identity ⊞ Log(X) = X builds a Values in one gtsam call (`retract`)."""
        return self.paths.logs(data)

    def bracket(self, a, b, stack=np.array):
        """The Lie bracket [a, b] of two tangent vectors, numpy or CasADi alike (`stack` builds
        the vector: np.array or a vertcat); None where the group is abelian (R<n>, SO2)."""
        return None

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

    def sym_canonical(self, d: ca.SX) -> ca.SX:
        """A kernel column in the form gtsam keeps the point in (angles in (-pi, pi])."""
        return d

    def sym_retract_data(self, d: ca.SX, delta: ca.SX) -> ca.SX:
        """The column of (the point of column d) ⊞ delta, canonical: what the generated
        retraction (Program's gm_retract) computes per step, and gtsam's `retract` does."""
        return self.sym_canonical(self.sym_data(self.sym_retract(self.value(d), delta)))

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

    # numeric geometry: the group is vector addition, numpy's own (nothing to generate)
    def warm(self) -> None:
        pass

    def retract(self, x, delta):
        return np.asarray(x, dtype=float) + delta

    def local(self, a, b):
        return np.asarray(b, dtype=float) - a

    def coordinates(self, data):
        return data.T.copy()


def _cross(a, b) -> list:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
