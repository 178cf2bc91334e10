"""The state manifolds, one type each in one registry: R<n>, SO2, SE2, SO3, SE3.

Each type knows, on top of its contract half (`schemas.manifolds`: tangent dimension, wire form):
- its *point*, the numpy value references, rollouts and the plant hold (R<n>, SO2 and SE2 as
  flat arrays [.., theta], SO3 as a 3x3 matrix, SE3 as a 4x4 homogeneous matrix), and the flat
  column (`data`) the compiled kernels read;
- its gtsam value and prior factor;
- ⊞/⊟ symbolically (`sym_retract`, `sym_local`: service/compiler/lie.py's Exp and Log), and
  numerically as the same expressions compiled (`generated.GroupPaths`; R<n>'s is numpy's +).
  Every group's ⊞ is gtsam's retraction X ⊞ δ = X Exp(δ), ⊟ is Log(X⁻¹ Y) (tests check both
  against gtsam, the reference). Tangent orders: SE2 [vx, vy, ω], SE3 [ω, v].

The compiler differentiates r(X ⊞ δ) at δ = 0. There only the first-order term of Exp matters,
so `chart` is X (I + δ^): the right-perturbation Jacobian, exactly, with no branch in the code.

One module per family: `base` (the type and R<n>), `planar` (SO2, SE2), `spatial` (SO3, SE3);
`generated` compiles the numeric paths; this package is the registry, and every name is
importable from `service.manifolds`.
"""

from __future__ import annotations

import functools

import numpy as np

from schemas.manifolds import spec
from service.manifolds.base import Euclidean, Manifold
from service.manifolds.planar import SE2, SO2
from service.manifolds.spatial import SE3, SO3

_TYPES: dict[str, type[Manifold]] = {"SO2": SO2, "SE2": SE2, "SO3": SO3, "SE3": SE3}


@functools.cache
def manifold(name: str) -> Manifold:
    """The registry: the manifold type for a name in the problem file (`R3`, `SE2`, ...)."""
    return _TYPES.get(name, Euclidean)(spec(name))


# SO(3)'s Exp and Log for the numeric paths that hold rotation matrices (the reference window,
# the simulator's autopilot, the dashboard): the group's own generated ⊞ and ⊟ at the identity
_I3 = np.eye(3)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Exp of a rotation vector (any 3-sequence) -> 3x3."""
    return manifold("SO3").retract(_I3, w)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Log of a rotation matrix -> its rotation vector."""
    return manifold("SO3").local(_I3, R)


def exp_so3_n(w: np.ndarray) -> np.ndarray:
    """exp_so3 of a stack of rotation vectors (n, 3) -> (n, 3, 3)."""
    so3, n = manifold("SO3"), w.shape[0]
    data = so3.paths.retracts(np.repeat(_I3.reshape(9, 1), n, axis=1), np.asarray(w, float).T)
    return data.T.reshape(n, 3, 3).transpose(0, 2, 1)  # each column is R ravelled column-major


def log_so3_n(R: np.ndarray) -> np.ndarray:
    """log_so3 of a stack of rotations (n, 3, 3) -> (n, 3)."""
    so3 = manifold("SO3")
    return so3.coordinates(so3.to_data_many(R))


__all__ = [
    "SE2",
    "SE3",
    "SO2",
    "SO3",
    "Euclidean",
    "Manifold",
    "exp_so3",
    "exp_so3_n",
    "log_so3",
    "log_so3_n",
    "manifold",
]
