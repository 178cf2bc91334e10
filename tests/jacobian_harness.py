"""One harness for every factor: analytic Jacobians vs central differences on the manifold.

`linearize(values)` gives the whitened Jacobian blocks A and b = -whitened error; perturbing each
variable along each tangent direction (R Exp(e), p + e) and differencing b gives the numerical
A. This treats gtsam's own factors and our CustomFactors the same way.
"""

from __future__ import annotations

import gtsam
import numpy as np

from service.manifolds import exp_so3


def perturb(values: gtsam.Values, key: int, direction: np.ndarray) -> gtsam.Values:
    out = gtsam.Values(values)
    try:
        R = values.atRot3(key)
        out.update(key, gtsam.Rot3(R.matrix() @ exp_so3(direction)))
        return out
    except RuntimeError:
        pass
    try:
        P = values.atPose3(key)
        out.update(key, P.retract(direction))
        return out
    except RuntimeError:
        pass
    out.update(key, values.atVector(key) + direction)
    return out


def key_dim(values: gtsam.Values, key: int) -> int:
    for getter, dim in (("atRot3", 3), ("atPose3", 6)):
        try:
            getattr(values, getter)(key)
            return dim
        except RuntimeError:
            continue
    return values.atVector(key).shape[0]


def whitened_error(factor: gtsam.NonlinearFactor, values: gtsam.Values) -> np.ndarray:
    _, b = factor.linearize(values).jacobian()
    return -np.asarray(b)


def jacobian_mismatch(
    factor: gtsam.NonlinearFactor, values: gtsam.Values, eps: float = 1e-6
) -> float:
    """Largest |analytic - numerical| over all blocks, relative to max(1, |numerical|)."""
    A, _ = factor.linearize(values).jacobian()
    A = np.asarray(A)
    numeric = []
    for key in factor.keys():
        dim = key_dim(values, key)
        cols = []
        for j in range(dim):
            e = np.zeros(dim)
            e[j] = eps
            plus = whitened_error(factor, perturb(values, key, e))
            minus = whitened_error(factor, perturb(values, key, -e))
            cols.append((plus - minus) / (2 * eps))
        numeric.append(np.column_stack(cols))
    N = np.hstack(numeric)
    assert N.shape == A.shape, (N.shape, A.shape)
    return float(np.max(np.abs(A - N)) / max(1.0, float(np.max(np.abs(N)))))


def random_values(compiled, rng: np.random.Generator, spread: float = 1.0) -> gtsam.Values:
    """A random point on the whole state/control manifold of a compiled problem."""
    p = compiled.problem
    values = gtsam.Values()
    for keys in compiled.state_keys:
        for c, key in keys.items():
            man = p.state[c]
            if man == "SO3":
                values.insert(key, gtsam.Rot3(exp_so3(rng.normal(size=3) * spread)))
            elif man == "SE3":
                values.insert(key, gtsam.Pose3.Expmap(rng.normal(size=6) * spread))
            else:
                values.insert(key, rng.normal(size=int(man[1:])) * spread)
    m = p.control_dim
    for key in compiled.control_keys:
        values.insert(key, rng.normal(size=m) * spread * 5.0)
    return values
