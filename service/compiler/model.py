"""A problem's model as CasADi expressions: continuous dynamics, the integrators and the
discrete dynamics residual, all on the manifold.

Points enter as their kernel columns (`Manifold.data` numbers per component) so that every
family's residual is a plain SX function of columns, controls and parameters; the families module
turns columns into right-perturbation Jacobians by the chain rule through each chart.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from schemas import expressions as ex
from schemas.problem import Problem
from service import rkmk
from service.compiler.expressions import lower, table
from service.manifolds import Manifold, manifold


class SymbolicModel:
    def __init__(self, problem: Problem):
        self.problem = problem
        spec = problem.expression_model
        self.integrator = spec.integrator
        self.manifolds: dict[str, Manifold] = {c: manifold(m) for c, m in problem.state.items()}
        self.parameters = {n: ca.DM(np.array(v, dtype=float)) for n, v in spec.parameters.items()}
        self.tables = {
            n: table(n, tab.method, tab.x, tab.values) for n, tab in problem.tables.items()
        }
        self.nodes = {c: ex.parse(spec.dynamics[c]) for c in problem.state}
        self.control_slices: dict[str, slice] = problem.control_slices()
        self.m = problem.control_dim
        self.position = problem.position
        # position/velocity pairs (p: v with both R<n>): eq. (10) integrates them second order
        self.pairs: dict[str, str] = {}
        for c, m in problem.state.items():
            w = problem.velocity_component(c)
            if w is not None and m.startswith("R") and problem.state[w] == m:
                self.pairs[c] = w

    # ------------------------------------------------------------------- symbols
    def columns(self, prefix: str) -> dict[str, ca.SX]:
        return {c: ca.SX.sym(f"{prefix}{c}", m.data) for c, m in self.manifolds.items()}

    def points(self, cols: dict[str, ca.SX]) -> dict[str, object]:
        return {c: self.manifolds[c].value(d) for c, d in cols.items()}

    def env(self, points: dict[str, object], u: ca.SX, t: ca.SX, ref: dict | None = None):
        env: dict[str, object] = dict(self.parameters)
        env.update(self.tables)
        env["t"] = t
        env.update(points)
        for name, sl in self.control_slices.items():
            env[name] = u[sl]
        if ref is not None:
            env["ref"] = ref
        return env

    # ------------------------------------------------------------------ dynamics
    def f(self, points: dict[str, object], u: ca.SX, t: ca.SX) -> dict[str, ca.SX]:
        """Tangent velocity of every component (continuous time)."""
        env = self.env(points, u, t)
        out = {}
        for c, node in self.nodes.items():
            out[c] = ca.reshape(lower(node, env), self.manifolds[c].dim, 1)
        return out

    def _retract(self, points: dict, tangent: dict[str, ca.SX], scale: float) -> dict:
        return {c: self.manifolds[c].sym_retract(x, scale * tangent[c]) for c, x in points.items()}

    def step(self, points: dict, u: ca.SX, t: ca.SX, dt: float) -> dict[str, object]:
        """x_{k+1} from x_k under u_k: the point that makes the dynamics residual zero."""
        if self.integrator == "euler":
            return self._retract(points, self.f(points, u, t), dt)
        if self.integrator == "eq10":
            k1 = self.f(points, u, t)
            move = {c: dt * k1[c] for c in points}
            for c, w in self.pairs.items():
                move[c] = move[c] + 0.5 * dt * dt * k1[w]
            return self._retract(points, move, 1.0)
        # Runge-Kutta-Munthe-Kaas (service/rkmk.py, which the numeric plant steps by too)
        mans = self.manifolds
        return rkmk.step(
            lambda x, tt: self.f(x, u, tt),
            lambda x, d: {c: mans[c].sym_retract(x[c], d[c]) for c in x},
            {c: functools.partial(m.bracket, stack=_vertcat) for c, m in mans.items()},
            points,
            t,
            dt,
        )

    def residual(self, p0: dict, u: ca.SX, p1: dict, t: ca.SX, dt: float) -> ca.SX:
        """The dynamics factor's rows, component by component in state order."""
        rows = []
        if self.integrator == "eq10":
            # eq. (10): Log(R0^T R1) - dt w; p1 - p0 - dt v0 - dt²/2 v'; v1 - v0 - dt v', the
            # position and velocity rows in the body frame of x_k as the paper writes them (the
            # rotation changes no norm, but it does change the Jacobians and so each GN step)
            f = self.f(p0, u, t)
            attitude = next((c for c, m in self.problem.state.items() if m == "SO3"), None)
            chain = set(self.pairs) | set(self.pairs.values())
            for c, m in self.manifolds.items():
                r = m.sym_local(p0[c], p1[c]) - dt * f[c]
                if c in self.pairs:
                    r = r - 0.5 * dt * dt * f[self.pairs[c]]
                if attitude is not None and c in chain and self.problem.state[c] == "R3":
                    r = ca.mtimes(p0[attitude].R.T, r)
                rows.append(r)
        else:
            pred = self.step(p0, u, t, dt)
            rows = [m.sym_local(pred[c], p1[c]) for c, m in self.manifolds.items()]
        return ca.vertcat(*rows)

    # ------------------------------------------------------------------ position
    def position_point(self, points: dict) -> ca.SX:
        """The position (R2/R3, or an SE2/SE3 pose's translation)."""
        return self.manifolds[self.position].sym_translation(points[self.position])

    def position_velocity(self, points: dict, u: ca.SX, t: ca.SX) -> ca.SX:
        """d/dt of the position in the world frame, from the dynamics."""
        xi = self.f(points, u, t)[self.position]
        return self.manifolds[self.position].sym_translation_rate(points[self.position], xi)

    # ---------------------------------------------------------------- chain rule
    def chart_jacobian(self, c: str, d: ca.SX) -> ca.SX:
        """d(column of X ⊞ δ)/dδ at δ = 0: the chain-rule factor to the tangent space."""
        m = self.manifolds[c]
        delta = ca.SX.sym("delta", m.dim)
        moved = m.sym_data(m.chart(d, delta))
        return ca.substitute(ca.jacobian(moved, delta), delta, ca.DM.zeros(m.dim))

    def time_derivative(self, h: ca.SX, cols: dict[str, ca.SX], u: ca.SX, t: ca.SX) -> ca.SX:
        """dh/dt along the dynamics: sum over components of dh/dδ_c · f_c (right-trivialised)."""
        f = self.f(self.points(cols), u, t)
        out = ca.jacobian(h, t) if ca.depends_on(h, t) else ca.SX.zeros(h.shape)
        for c, d in cols.items():
            if ca.depends_on(h, d):
                out = out + ca.mtimes(ca.mtimes(ca.jacobian(h, d), self.chart_jacobian(c, d)), f[c])
        return out


def _vertcat(items: list) -> ca.SX:
    return ca.vertcat(*items)
