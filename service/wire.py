"""Wire values <-> solver values: the state on the wire is keyed by component, SO3 as a unit
quaternion [w, x, y, z], SE3 as [qw, qx, qy, qz, x, y, z], R<n> as n numbers."""

from __future__ import annotations

import gtsam
import numpy as np

from schemas.problem import Problem, manifold_ambient
from service.errors import InputError
from service.manifolds import matrix_to_quat, pose3, pose3_to_list, rot3

QUAT_TOLERANCE = 1e-3


def parse_state(problem: Problem, state: dict[str, list[float]], path: str = "state") -> dict:
    """Wire state -> per-component numpy/gtsam-ready values; InputError names the field."""
    if not isinstance(state, dict):
        raise InputError("invalid_request", "state must be a mapping of components", path)
    for name in state:
        if name not in problem.state:
            known = ", ".join(problem.state)
            raise InputError(
                "unknown_component",
                f"unknown component {name!r} (known: {known})",
                f"{path}.{name}",
            )
    out = {}
    for name, manifold in problem.state.items():
        if name not in state:
            raise InputError("invalid_request", f"missing component {name!r}", f"{path}.{name}")
        value = state[name]
        n = manifold_ambient(manifold)
        if not isinstance(value, list | tuple) or len(value) != n:
            raise InputError(
                "invalid_request", f"{manifold} component needs {n} numbers", f"{path}.{name}"
            )
        arr = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise InputError("non_finite", "values must be finite numbers", f"{path}.{name}")
        if manifold in ("SO3", "SE3"):
            norm = float(np.linalg.norm(arr[:4]))
            if abs(norm - 1.0) > QUAT_TOLERANCE:
                raise InputError(
                    "not_unit_quaternion",
                    f"quaternion [w, x, y, z] must have unit norm (got {norm:.6g})",
                    f"{path}.{name}",
                )
        out[name] = arr
    return out


def to_gtsam(manifold: str, value: object) -> object:
    if manifold == "SO3":
        if isinstance(value, np.ndarray) and value.shape == (3, 3):
            return gtsam.Rot3(value)
        return rot3(value)  # type: ignore[arg-type]
    if manifold == "SE3":
        return pose3(value)  # type: ignore[arg-type]
    return np.asarray(value, dtype=float)


def to_wire(manifold: str, value: object) -> list[float]:
    if manifold == "SO3":
        return matrix_to_quat(value.matrix())  # type: ignore[attr-defined]
    if manifold == "SE3":
        return pose3_to_list(value)  # type: ignore[arg-type]
    return [float(x) for x in np.asarray(value)]


def reference_to_wire(manifold: str, value: object) -> list[float]:
    if manifold == "SO3" and isinstance(value, np.ndarray) and value.shape == (3, 3):
        return matrix_to_quat(value)
    return to_wire(manifold, to_gtsam(manifold, value))
