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
        stacked = ca.vertcat(*outputs)
        self._jac = ca.Function(
            "px4_map_du", [*cols.values(), u], [stacked, ca.jacobian(stacked, u)]
        )
        self.m = model.m
        self._comps = list(problem.state)
        self._mans = [manifold(problem.state[c]) for c in self._comps]
        self._controls = list(problem.controls)
        # A mapping of the controls alone needs no state (a playback step has none at hand).
        xs = ca.vertcat(*cols.values())
        self.uses_state = any(bool(ca.depends_on(o, xs)) for o in outputs)

    def _data(self, x: Mapping[str, Sequence[float]]) -> list[np.ndarray]:
        pairs = zip(self._comps, self._mans, strict=True)
        return [m.to_data(m.codec.decode(x[c])) for c, m in pairs]

    def controls_for(
        self,
        target: Mapping[str, Sequence[float]],
        x: Mapping[str, Sequence[float]],
        lo: np.ndarray,
        hi: np.ndarray,
        start: np.ndarray | None = None,
        iterations: int = 5,
    ) -> np.ndarray:
        """The controls, inside [lo, hi], whose setpoint is closest to `target` at state x: what
        a vehicle's own controller (PX4's rover velocity loop) makes of a setpoint, for the
        simulator. Damped Gauss-Newton on the mapping's CasADi Jacobian; exact in one step
        for a mapping linear in the controls (a rover's [v, 0, 0], w)."""
        want = np.concatenate([np.ravel(np.asarray(target[f], dtype=float)) for f in self.fields])
        data = self._data(x)
        u = np.clip(np.zeros(self.m) if start is None else np.asarray(start, float), lo, hi)
        for _ in range(iterations):
            y, J = (np.asarray(v, dtype=float) for v in self._jac(*data, u))
            r = y.ravel() - want
            if not np.all(np.isfinite(r)) or np.linalg.norm(r) < 1e-10:
                break
            J = J.reshape(r.size, self.m)
            step = np.linalg.solve(J.T @ J + 1e-9 * np.eye(self.m), J.T @ r)
            u = np.clip(u - step, lo, hi)
        return u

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
                m.to_data(m.codec.decode(x[c]))
                for c, m in zip(self._comps, self._mans, strict=True)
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
