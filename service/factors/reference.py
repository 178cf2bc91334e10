"""Eq. (14) reference factors x_k ⊟ x_k^ref as gtsam's own C++ priors (no Python callback).

PriorFactorRot3's error is Log(R_ref^T R), the convention of DESIGN.md; PriorFactorPose3 uses
gtsam's [w, t] tangent ordering.
"""

from __future__ import annotations

import gtsam
import numpy as np


def prior(manifold: str, key: int, value: object, noise: gtsam.noiseModel.Base):
    if manifold == "SO3":
        return gtsam.PriorFactorRot3(key, value, noise)
    if manifold == "SE3":
        return gtsam.PriorFactorPose3(key, value, noise)
    if manifold == "R3":
        return gtsam.PriorFactorPoint3(key, np.asarray(value, float), noise)
    return gtsam.PriorFactorVector(key, np.asarray(value, float), noise)
