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

One module per family: `base` (the type and R<n>), `planar` (SO2, SE2), `spatial` (SO3, SE3);
this package is the registry, and every name is importable from `service.manifolds`.
"""

from __future__ import annotations

import functools

from schemas.manifolds import spec
from service.manifolds.base import Euclidean, Manifold
from service.manifolds.planar import SE2, SO2
from service.manifolds.spatial import SE3, SO3

_TYPES: dict[str, type[Manifold]] = {"SO2": SO2, "SE2": SE2, "SO3": SO3, "SE3": SE3}


@functools.cache
def manifold(name: str) -> Manifold:
    """The registry: the manifold type for a name in the problem file (`R3`, `SE2`, ...)."""
    return _TYPES.get(name, Euclidean)(spec(name))


__all__ = ["SE2", "SE3", "SO2", "SO3", "Euclidean", "Manifold", "manifold"]
