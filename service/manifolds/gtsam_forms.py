"""Each group's gtsam value (Vector, Rot2, Pose2, Rot3, Pose3) and prior factor: the adapter
between the group and gtsam's factor graph, apart from the group's math (gtsam builds the
general path's graph and is the tests' reference; the numeric paths are the group's own).

One form for every group: gtsam names a type's accessor `Values.at<Kind>` and its prior
`PriorFactor<Kind>`, so a group needs only its kind and the two conversions between its point
and the gtsam value (KINDS)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import gtsam
import numpy as np

if TYPE_CHECKING:
    from service.manifolds.base import Manifold


def _vector(x) -> np.ndarray:  # noqa: ANN001 - a point or a gtsam Vector
    return np.asarray(x, dtype=float)


# kind -> (point -> gtsam value, gtsam value -> point)
KINDS: dict[str, tuple[Callable, Callable]] = {
    "Vector": (_vector, _vector),
    "Rot2": (lambda x: gtsam.Rot2(float(np.ravel(x)[0])), lambda v: np.array([v.theta()])),
    "Pose2": (
        lambda x: gtsam.Pose2(*(float(v) for v in x)),
        lambda v: np.array([v.x(), v.y(), v.theta()]),
    ),
    "Rot3": (lambda x: gtsam.Rot3(_vector(x)), lambda v: v.matrix()),
    "Pose3": (lambda x: gtsam.Pose3(_vector(x)), lambda v: v.matrix()),
}


class GtsamForm:
    """A group's gtsam value of kind `kind` (a key of KINDS)."""

    def __init__(self, group: Manifold, kind: str = "Vector"):
        self.group, self.kind = group, kind
        self._make, self._point = KINDS[kind]
        self._at = getattr(gtsam.Values, f"at{kind}")
        self._prior = getattr(gtsam, f"PriorFactor{kind}")

    def value(self, x: np.ndarray) -> object:
        """The point as the gtsam value of its variable."""
        return self._make(x)

    def at(self, values: gtsam.Values, key: int) -> object:
        return self._at(values, key)

    def point(self, value: object) -> np.ndarray:
        """A gtsam value -> the point."""
        return self._point(value)

    def prior(self, key: int, x: np.ndarray, noise) -> gtsam.NonlinearFactor:  # noqa: ANN001
        return self._prior(key, self.value(x), noise)

    def read(self, values: gtsam.Values, keys: list[int], out: np.ndarray) -> None:
        """Write every key's point into the columns of `out` (data x len(keys))."""
        at, point, data = self._at, self._point, self.group.to_data
        for j, key in enumerate(keys):
            out[:, j] = data(point(at(values, key)))
