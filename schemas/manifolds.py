"""The state manifolds as the contract sees them: a name, a tangent dimension and a wire form.

The service extends each of these with its gtsam value and symbolic chart
(`service/manifolds.py`); this half holds only what a client in any language needs to write a
state: how many numbers a component takes and what they mean.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

QUAT_TOLERANCE = 1e-3
_EUCLIDEAN = re.compile(r"^R([1-9][0-9]?)$")


@dataclass(frozen=True)
class ManifoldSpec:
    """One manifold: `dim` tangent coordinates, `wire` numbers on the wire."""

    name: str
    dim: int
    wire: int
    wire_form: str
    quaternion: bool = False  # the wire form starts with a unit quaternion [w, x, y, z]
    translation: int = 0  # dimension of the translation a position factor can use (0: none)

    def check_wire(self, value: list[float]) -> None:
        """Raise ValueError unless `value` is a finite wire form of this manifold."""
        if len(value) != self.wire:
            raise ValueError(f"{self.name} needs {self.wire} numbers ({self.wire_form})")
        if not all(isinstance(x, int | float) and math.isfinite(x) for x in value):
            raise ValueError("values must be finite numbers")
        if self.quaternion:
            norm = math.sqrt(sum(x * x for x in value[:4]))
            if abs(norm - 1.0) > QUAT_TOLERANCE:
                raise ValueError(f"quaternion [w, x, y, z] must have unit norm (got {norm:.6g})")


GROUPS: dict[str, ManifoldSpec] = {
    "SO2": ManifoldSpec("SO2", 1, 1, "[theta] in rad"),
    "SE2": ManifoldSpec("SE2", 3, 3, "[x, y, theta]: m, m, rad", translation=2),
    "SO3": ManifoldSpec("SO3", 3, 4, "unit quaternion [w, x, y, z]", quaternion=True),
    "SE3": ManifoldSpec(
        "SE3", 6, 7, "[qw, qx, qy, qz, x, y, z]: unit quaternion then m", True, translation=3
    ),
}
NAMES = "R<n> (n = 1..99), SO2, SE2, SO3 or SE3"


def spec(name: str) -> ManifoldSpec:
    """The manifold called `name`; ValueError names the accepted forms otherwise."""
    if name in GROUPS:
        return GROUPS[name]
    m = _EUCLIDEAN.match(name)
    if m is None:
        raise ValueError(f"manifold must be {NAMES}, got {name!r}")
    n = int(m.group(1))
    return ManifoldSpec(name, n, n, f"{n} numbers", translation=n if n in (2, 3) else 0)


def dim(name: str) -> int:
    return spec(name).dim


def wire_size(name: str) -> int:
    return spec(name).wire
