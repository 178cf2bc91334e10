"""A problem's `px4:` mapping (schemas/px4.py) as numbers: the expressions lowered once to a
CasADi function of the state and the controls (the safe expression language, never eval),
evaluated per setpoint."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import casadi as ca
import numpy as np

from schemas import expressions as ex
from schemas.problem import Problem
from schemas.px4 import SHAPES, AnyMapping
from service.compiler.expressions import lower
from service.compiler.model import SymbolicModel
from service.manifolds import manifold


class SetpointMap:
    """mapping(u, x) -> {field: numbers} for the fields of the problem's px4 mapping."""

    def __init__(self, problem: Problem, mapping: AnyMapping) -> None:
        self.mapping = mapping
        self.setpoint = mapping.setpoint
        self.fields = [f for f in SHAPES[mapping.setpoint] if getattr(mapping, f) is not None]
        model = SymbolicModel(problem)
        cols = model.columns("x")
        u = ca.SX.sym("u", model.m)
        env = model.env(model.points(cols), u, ca.SX.sym("t"))
        outputs = [ca.vec(lower(ex.parse(getattr(mapping, f)), env)) for f in self.fields]
        self._fn = ca.Function("px4_map", [*cols.values(), u], outputs)
        self._comps = list(problem.state)
        self._mans = [manifold(problem.state[c]) for c in self._comps]
        self._controls = list(problem.controls)
        # A mapping of the controls alone needs no state (a playback step has none at hand).
        xs = ca.vertcat(*cols.values())
        self.uses_state = any(bool(ca.depends_on(o, xs)) for o in outputs)

    def __call__(
        self, u: Mapping[str, Sequence[float]], x: Mapping[str, Sequence[float]] | None = None
    ) -> dict[str, np.ndarray]:
        uv = np.concatenate([np.ravel(np.asarray(u[c], dtype=float)) for c in self._controls])
        if x is None:
            if self.uses_state:
                raise ValueError("the px4 mapping reads the state, and none was given")
            data = [np.zeros(m.data) for m in self._mans]
        else:
            data = [
                m.to_data(m.from_wire(x[c])) for c, m in zip(self._comps, self._mans, strict=True)
            ]
        out = self._fn(*data, uv)
        if not isinstance(out, list | tuple):
            out = [out]
        values = {
            f: np.asarray(o, dtype=float).ravel() for f, o in zip(self.fields, out, strict=True)
        }
        if not all(np.all(np.isfinite(v)) for v in values.values()):
            raise ValueError("the px4 mapping gave a non-finite setpoint")
        return values
