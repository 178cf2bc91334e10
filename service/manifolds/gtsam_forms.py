"""Each group's gtsam value (Vector, Rot2, Pose2, Rot3, Pose3) and prior factor: the adapter
between the group and gtsam's factor graph, apart from the group's math (gtsam builds the
general path's graph and is the tests' reference; the numeric paths are the group's own).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import gtsam
import numpy as np

if TYPE_CHECKING:
    from service.manifolds.base import Manifold


class GtsamForm:
    """R<n>: a gtsam Vector."""

    def __init__(self, group: Manifold):
        self.group = group

    def value(self, x: np.ndarray) -> object:
        """The point as the gtsam value of its variable."""
        return np.asarray(x, dtype=float)

    def at(self, values: gtsam.Values, key: int) -> object:
        return values.atVector(key)

    def point(self, value: object) -> np.ndarray:
        """A gtsam value -> the point."""
        return np.asarray(value, dtype=float)

    def prior(self, key: int, x: np.ndarray, noise) -> gtsam.NonlinearFactor:
        return gtsam.PriorFactorVector(key, np.asarray(x, dtype=float), noise)

    def read(self, values: gtsam.Values, keys: list[int], out: np.ndarray) -> None:
        """Write every key's point into the columns of `out` (data x len(keys))."""
        for j, key in enumerate(keys):
            out[:, j] = values.atVector(key)


class Rot2Form(GtsamForm):
    def value(self, x):
        return gtsam.Rot2(float(np.ravel(x)[0]))

    def at(self, values, key):
        return values.atRot2(key)

    def point(self, value):
        return np.array([value.theta()])

    def prior(self, key, x, noise):
        return gtsam.PriorFactorRot2(key, self.value(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            out[0, j] = values.atRot2(key).theta()


class Pose2Form(GtsamForm):
    def value(self, x):
        return gtsam.Pose2(*(float(v) for v in x))

    def at(self, values, key):
        return values.atPose2(key)

    def point(self, value):
        return np.array([value.x(), value.y(), value.theta()])

    def prior(self, key, x, noise):
        return gtsam.PriorFactorPose2(key, self.value(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            P = values.atPose2(key)
            out[0, j], out[1, j], out[2, j] = P.x(), P.y(), P.theta()


class Rot3Form(GtsamForm):
    def value(self, x):
        return gtsam.Rot3(np.asarray(x, dtype=float))

    def at(self, values, key):
        return values.atRot3(key)

    def point(self, value):
        return value.matrix()

    def prior(self, key, x, noise):
        return gtsam.PriorFactorRot3(key, self.value(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            out[:, j] = values.atRot3(key).matrix().ravel(order="F")


class Pose3Form(GtsamForm):
    def value(self, x):
        return gtsam.Pose3(np.asarray(x, dtype=float))

    def at(self, values, key):
        return values.atPose3(key)

    def point(self, value):
        return value.matrix()

    def prior(self, key, x, noise):
        return gtsam.PriorFactorPose3(key, self.value(x), noise)

    def read(self, values, keys, out):
        for j, key in enumerate(keys):
            out[:, j] = self.group.to_data(values.atPose3(key).matrix())
