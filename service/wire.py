"""Wire state -> numeric points: keyed by component, each in its manifold's wire form
(`schemas.manifolds`); every failure is an InputError naming the field."""

from __future__ import annotations

import math

import numpy as np

from schemas.problem import Problem
from service.errors import InputError
from service.manifolds import manifold


def parse_state(problem: Problem, state: dict[str, list[float]], path: str = "state") -> dict:
    """Wire state -> per-component numpy points; InputError names the field."""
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
    for name, man in problem.state.items():
        if name not in state:
            raise InputError("invalid_request", f"missing component {name!r}", f"{path}.{name}")
        value = state[name]
        s = manifold(man).spec  # cached: spec() parses an R<n> name each call
        if not isinstance(value, list | tuple) or len(value) != s.wire:
            raise InputError(
                "invalid_request", f"{man} component needs {s.wire} numbers", f"{path}.{name}"
            )
        arr = np.asarray(value, dtype=float)
        if arr.ndim != 1:
            raise InputError(
                "invalid_request", f"{man} component needs {s.wire} numbers", f"{path}.{name}"
            )
        xs = arr.tolist()  # a few numbers: math on floats beats numpy's per-call cost here
        if not all(map(math.isfinite, xs)):
            raise InputError("non_finite", "values must be finite numbers", f"{path}.{name}")
        if s.quaternion:  # its length and finiteness hold by now: the unit norm is left to check
            try:
                s.check_wire(xs)
            except ValueError as e:
                raise InputError("not_unit_quaternion", str(e), f"{path}.{name}") from None
        out[name] = manifold(man).codec.decode(arr)
    return out
