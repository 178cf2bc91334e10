"""Sigma specs from the problem file -> gtsam noise models."""

from __future__ import annotations

import gtsam
import numpy as np


def sigmas(spec: float | list[float], dim: int) -> np.ndarray:
    if isinstance(spec, list):
        return np.asarray(spec, float)
    return np.full(dim, float(spec))


def diagonal(spec: float | list[float], dim: int) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas(spec, dim))
