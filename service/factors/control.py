"""Control factors: eq. (12) bounds (hinge), eq. (13) rate (BetweenFactorVector), reference."""

from __future__ import annotations

import gtsam
import numpy as np

from service.batch import callback


def control_rate(u_prev: int, u: int, noise: gtsam.noiseModel.Base) -> gtsam.BetweenFactorVector:
    dim = noise.dim()
    return gtsam.BetweenFactorVector(u_prev, u, np.zeros(dim), noise)


def control_bounds(
    u: int, lo: np.ndarray, hi: np.ndarray, noise, cache: tuple | None = None
) -> gtsam.CustomFactor:
    """max(u - u_max, 0) + max(u_min - u, 0) element-wise; unbounded elements are +-inf."""
    dim = lo.shape[0]

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        x = values.atVector(u)
        over = x - hi
        under = lo - x
        err = np.maximum(over, 0.0) + np.maximum(under, 0.0)
        if H is not None:
            H[0] = np.diag((over > 0.0).astype(float) - (under > 0.0).astype(float))
        return err

    assert noise.dim() == dim
    return gtsam.CustomFactor(noise, [u], callback(error, cache))
