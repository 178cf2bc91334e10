"""Factor families: one residual template evaluated at a contiguous range of steps.

A family's single-step function takes the kernel columns of the variables it connects, the step's
control vector (if it reads one) and its per-step parameters, and returns the residual rows and
one right-perturbation Jacobian per variable: J = ∂r/∂column · ∂column(X ⊞ δ)/∂δ at δ = 0. Every
family of the paper (dynamics, CBF, vCBF, geofence, control bounds) and every generic one
(expression, inequality, barrier) is built here from expressions; none is hand-derived.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import gtsam
import numpy as np

from schemas import expressions as ex
from schemas.problem import (
    BarrierFactor,
    CbfFactor,
    ControlBoundsFactor,
    DynamicsFactor,
    ExpressionFactor,
    GeofenceFactor,
    InequalityFactor,
    Problem,
    VcbfFactor,
)
from service.compiler.expressions import lower
from service.compiler.model import SymbolicModel

BIG = 1e20  # an absent bound: finite so no inf * 0 reaches a Jacobian


@dataclass(frozen=True)
class Var:
    """A variable of a family's step: a state component at step k + offset, or u_k (None)."""

    component: str | None
    offset: int = 0


@dataclass
class Family:
    kind: str  # initial, reference, terminal, control_reference, dynamics, control_bounds,
    # cbf, vcbf, geofence, expression, inequality, barrier
    steps: range
    variables: list[Var]
    rows: int
    fn: ca.Function  # (columns..., params) -> (r, J_1, ..., J_m)
    whiten: np.ndarray  # rows x rows, the noise model's sqrt information: whitened = whiten @ r
    names: list[tuple[str, slice]]  # per step: "{name}[k]" templates and their rows
    params: int = 0
    # what the solver writes into the parameters: "", "time", "obstacles", "context",
    # "targets" (the columns of `targets`' reference points), "controls" (u_ref)
    param_kind: str = ""
    targets: list[str] = field(default_factory=list)
    obstacles: list[str] = field(default_factory=list)  # obstacle families: rows' obstacles
    margins: list[float] = field(default_factory=list)
    hinge: bool = False


def _whitening(noise: gtsam.noiseModel.Base) -> np.ndarray:
    return np.asarray(noise.R())


def _sigmas(s: float | list[float], n: int) -> np.ndarray:
    return np.full(n, float(s)) if not isinstance(s, list) else np.asarray(s, dtype=float)


class Builder:
    """Builds the families of one problem from its symbolic model."""

    def __init__(self, problem: Problem, model: SymbolicModel):
        self.problem = problem
        self.model = model
        self.N = problem.horizon.steps
        self.dt = problem.horizon.dt

    # --------------------------------------------------------------- machinery
    def _function(
        self,
        name: str,
        variables: list[Var],
        cols: dict[Var, ca.SX],
        u: ca.SX,
        params: ca.SX,
        r: ca.SX,
    ) -> ca.Function:
        ins, outs = [], [r]
        for v in variables:
            if v.component is None:
                ins.append(u)
                outs.append(ca.jacobian(r, u))
            else:
                d = cols[v]
                ins.append(d)
                outs.append(ca.mtimes(ca.jacobian(r, d), self.model.chart_jacobian(v.component, d)))
        ins.append(params)
        return ca.Function(name, ins, [ca.densify(o) for o in outs])

    def _step_symbols(self, offsets: tuple[int, ...] = (0,)):
        cols = {off: self.model.columns(f"x{off}_") for off in offsets}
        u = ca.SX.sym("u", self.model.m)
        t = ca.SX.sym("t")
        return cols, u, t

    def _variables(self, r: ca.SX, cols: dict[int, dict[str, ca.SX]], u: ca.SX):
        """The variables r actually depends on, and their column symbols."""
        variables, by_var = [], {}
        for off, cs in cols.items():
            for c, d in cs.items():
                if ca.depends_on(r, d):
                    v = Var(c, off)
                    variables.append(v)
                    by_var[v] = d
        if ca.depends_on(r, u):
            variables.append(Var(None))
        return variables, by_var

    def _steps(self, uses_u: bool, spec_steps: object = "all") -> range:
        N = self.N
        if spec_steps == "terminal":
            return range(N, N + 1)
        if isinstance(spec_steps, list):
            return range(spec_steps[0], spec_steps[1] + 1)
        return range(0, N) if uses_u else range(1, N + 1)

    def _family(self, kind, r, cols, u, params, steps, noise, names, **extra) -> Family:
        variables, by_var = self._variables(r, cols, u)
        if not variables:  # a constant residual still needs a variable for gtsam: x_k's first
            first = next(iter(cols[0]))
            variables, by_var = [Var(first, 0)], {Var(first, 0): cols[0][first]}
        fn = self._function(kind, variables, by_var, u, params, r)
        return Family(
            kind=kind,
            steps=steps,
            variables=variables,
            rows=r.shape[0],
            fn=fn,
            whiten=_whitening(noise),
            names=names,
            params=params.shape[0],
            **extra,
        )

    # ------------------------------------------------------------------ families
    def priors(self) -> list[Family]:
        """x_0 (P_0 of eq. 8), the reference (eq. 14) and terminal (P of eq. 4) priors and the
        control reference: families whose targets the solver writes each tick."""
        p, N = self.problem, self.N
        out = [
            self.prior("initial", {c: p.solver.initial_sigma for c in p.state}, range(1), "initial")
        ]
        ref, term = p.factor("reference"), p.factor("terminal")
        last = N - 1 if term is not None else N
        if ref is not None and last >= 1:
            out.append(self.prior("reference", ref.sigma, range(1, last + 1), "reference[{k}]"))
        if term is not None:
            out.append(self.prior("terminal", term.sigma, range(N, N + 1), "terminal"))
        cref = p.factor("control_reference")
        if cref is not None:
            out.append(self.control_reference(cref.sigma))
        return out

    def from_factors(self) -> list[Family]:
        """The families of the file's other factors, in the file's order."""
        out = []
        for spec in self.problem.factors:
            if isinstance(spec, DynamicsFactor):
                out.append(self.dynamics(spec))
            elif isinstance(spec, ControlBoundsFactor):
                out.append(self.control_bounds(spec))
            elif isinstance(spec, CbfFactor | VcbfFactor):
                fam = self.obstacles(spec)
                if fam is not None:
                    out.append(fam)
            elif isinstance(spec, GeofenceFactor):
                out.append(self.geofence(spec))
            elif isinstance(spec, ExpressionFactor | InequalityFactor | BarrierFactor):
                out.append(self.generic(spec))
        return out

    def prior(self, kind: str, sigma: dict, steps: range, name: str) -> Family:
        """x_k ⊟ target_k per weighted component (eq. 14, P of eq. 4, P_0 of eq. 8): Log of
        target⁻¹ x, gtsam's prior error; the targets are per-step parameters (their columns)."""
        m = self.model
        cols, u, t = self._step_symbols()
        comps = list(sigma)
        targets = {c: ca.SX.sym(f"ref_{c}", m.manifolds[c].data) for c in comps}
        pts, ref = m.points(cols[0]), m.points(targets)
        r = ca.vertcat(*[m.manifolds[c].sym_local(ref[c], pts[c]) for c in comps])
        sig = np.concatenate([_sigmas(sigma[c], m.manifolds[c].dim) for c in comps])
        params = ca.vertcat(*targets.values())
        return self._family(
            kind,
            r,
            cols,
            u,
            params,
            steps,
            gtsam.noiseModel.Diagonal.Sigmas(sig),
            [(name, slice(0, r.shape[0]))],
            param_kind="targets",
            targets=comps,
        )

    def control_reference(self, sigma: float | list[float]) -> Family:
        """u_k - u_k^ref, the targets per-step parameters."""
        cols, u, t = self._step_symbols()
        target = ca.SX.sym("u_ref", self.model.m)
        noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(sigma, self.model.m))
        return self._family(
            "control_reference",
            u - target,
            cols,
            u,
            target,
            range(0, self.N),
            noise,
            [("control_reference[{k}]", slice(0, self.model.m))],
            param_kind="controls",
        )

    def dynamics(self, spec: DynamicsFactor) -> Family:
        cols, u, t = self._step_symbols((0, 1))
        m = self.model
        r = m.residual(m.points(cols[0]), u, m.points(cols[1]), t, self.dt)
        noise = self._dynamics_noise(spec)
        steps = range(0, self.N)
        return self._family(
            "dynamics",
            r,
            cols,
            u,
            t,
            steps,
            noise,
            [("dynamics[{k}]", slice(0, r.shape[0]))],
            param_kind="time",
        )

    def _dynamics_noise(self, spec: DynamicsFactor) -> gtsam.noiseModel.Base:
        dims = {c: mm.dim for c, mm in self.model.manifolds.items()}
        offsets, i = {}, 0
        for c, d in dims.items():
            offsets[c] = slice(i, i + d)
            i += d
        if spec.sigma is not None:
            s = np.concatenate([_sigmas(spec.sigma[c], d) for c, d in dims.items()])
            return gtsam.noiseModel.Diagonal.Sigmas(s)
        # eq. (11): rotation rows sigma_w² dt², each position/velocity pair the acceleration
        # noise's [[dt²/4, dt/2], [dt/2, 1]] sigma_a² dt² (singular: `regularization` is added)
        dt, sa2, sw2 = self.dt, spec.sigma_acc**2, spec.sigma_omega**2
        P = np.zeros((i, i))
        for c, sl in offsets.items():
            if self.problem.state[c] in ("SO2", "SO3"):
                P[sl, sl] = sw2 * np.eye(dims[c])
        for c, w in self.model.pairs.items():
            a, b, n = offsets[c], offsets[w], dims[c]
            P[a, a] = 0.25 * dt * dt * sa2 * np.eye(n)
            P[a, b] = P[b, a] = 0.5 * dt * sa2 * np.eye(n)
            P[b, b] = sa2 * np.eye(n)
        P *= dt * dt
        P += spec.regularization * np.diag(np.diag(P))
        if np.any(np.diag(P) <= 0):  # the schema's eq. (11) check lets none through
            raise ValueError("eq. (11) noise leaves a dynamics row without covariance")
        return gtsam.noiseModel.Gaussian.Covariance(P)

    def control_bounds(self, spec: ControlBoundsFactor) -> Family:
        cols, u, t = self._step_symbols()
        lo = np.concatenate(
            [
                np.array(c.min, float) if c.min else np.full(c.dim, -BIG)
                for c in self.problem.controls.values()
            ]
        )
        hi = np.concatenate(
            [
                np.array(c.max, float) if c.max else np.full(c.dim, BIG)
                for c in self.problem.controls.values()
            ]
        )
        r = ca.fmax(u - ca.DM(hi), 0) + ca.fmax(ca.DM(lo) - u, 0)
        noise = gtsam.noiseModel.Isotropic.Sigma(self.model.m, spec.sigma)
        params = ca.SX.sym("none", 0)
        return self._family(
            "control_bounds",
            r,
            cols,
            u,
            params,
            range(0, self.N),
            noise,
            [("control_bounds[{k}]", slice(0, self.model.m))],
            hinge=True,
        )

    def obstacles(self, spec: CbfFactor | VcbfFactor) -> Family | None:
        """Every obstacle's row at a step in one factor: they share the step's variables."""
        names = spec.obstacles or [o.name for o in self.problem.obstacles]
        if not names:
            return None
        by_name = {o.name: o for o in self.problem.obstacles}
        m = self.model
        cols, u, t = self._step_symbols()
        d = self.problem.position_dim
        n = len(names)
        # per obstacle: centre (d), velocity (d), safe distance
        params = ca.SX.sym("obstacles", n * (2 * d + 1))
        pts = m.points(cols[0])
        p = m.position_point(pts)
        pdot = m.position_velocity(pts, u, t)
        rows = []
        for i, name in enumerate(names):
            base = i * (2 * d + 1)
            c, vo, ds = (
                params[base : base + d],
                params[base + d : base + 2 * d],
                params[base + 2 * d],
            )
            mask = np.ones(d)
            if by_name[name].shape == "cylinder" and d == 3:
                mask[2] = 0.0  # a vertical cylinder: distances in the horizontal plane
            q = (p - c) * ca.DM(mask)
            w = (pdot - vo) * ca.DM(mask)
            # h(q, w) = 1/d_s - 1/|q| (eq. 19), + gamma n^T w for the vCBF (eqs. 20-22); dh/dt
            # by AD along the relative motion q' = w, w' = p'' (p'' by AD along the dynamics;
            # the obstacle's own acceleration is not predicted)
            qs, ws = ca.SX.sym("q", d), ca.SX.sym("w", d)
            ns = ca.fmax(ca.norm_2(qs), 1e-6)
            hs = 1 / ds - 1 / ns
            if isinstance(spec, VcbfFactor):
                hs = hs + spec.gamma * ca.dot(qs / ns, ws)
            hdot_s = ca.mtimes(ca.jacobian(hs, qs), ws)
            subs_from, subs_to = [qs, ws], [q, w]
            if isinstance(spec, VcbfFactor):
                acs = ca.SX.sym("a", d)
                hdot_s = hdot_s + ca.mtimes(ca.jacobian(hs, ws), acs)
                acc = m.time_derivative(pdot, cols[0], u, t) * ca.DM(mask)
                subs_from, subs_to = [qs, ws, acs], [q, w, acc]
            h, hdot = ca.substitute([hs, hdot_s], subs_from, subs_to)
            rows.append(ca.fmax(-(hdot + spec.alpha * h), 0))
        r = ca.vertcat(*rows)
        uses_u = ca.depends_on(r, u)
        steps = range(0, self.N) if isinstance(spec, VcbfFactor) else self._steps(uses_u)
        noise = gtsam.noiseModel.Isotropic.Sigma(n, spec.sigma)
        templates = [
            (f"{spec.type}[{name}][{{k}}]", slice(i, i + 1)) for i, name in enumerate(names)
        ]
        return self._family(
            spec.type,
            r,
            cols,
            u,
            params,
            steps,
            noise,
            templates,
            hinge=True,
            param_kind="obstacles",
            obstacles=names,
            margins=[spec.margin] * n,
        )

    def geofence(self, spec: GeofenceFactor) -> Family:
        m = self.model
        cols, u, t = self._step_symbols()
        pts = m.points(cols[0])
        p, pdot = m.position_point(pts), m.position_velocity(pts, u, t)
        rows = []
        for hs in self.problem.geofence.halfspaces():  # type: ignore[union-attr]
            nv = np.array(hs.normal, float)
            h = hs.offset - spec.margin * float(np.linalg.norm(nv)) - ca.dot(ca.DM(nv), p)
            hdot = -ca.dot(ca.DM(nv), pdot)
            rows.append(ca.fmax(-(hdot + spec.alpha * h), 0))
        r = ca.vertcat(*rows)
        noise = gtsam.noiseModel.Isotropic.Sigma(len(rows), spec.sigma)
        templates = [(f"geofence[{j}][{{k}}]", slice(j, j + 1)) for j in range(len(rows))]
        return self._family(
            "geofence",
            r,
            cols,
            u,
            ca.SX.sym("none", 0),
            self._steps(ca.depends_on(r, u)),
            noise,
            templates,
            hinge=True,
        )

    def generic(self, spec: ExpressionFactor | InequalityFactor | BarrierFactor) -> Family:
        m = self.model
        cols, u, t = self._step_symbols()
        d = max(self.problem.position_dim, 1)
        ctx = ca.SX.sym("context", 2 * d + 2)  # t, ref.position, ref.velocity, ref.yaw
        ref = {
            "position": ctx[1 : 1 + d],
            "velocity": ctx[1 + d : 1 + 2 * d],
            "yaw": ctx[1 + 2 * d],
        }
        env = m.env(m.points(cols[0]), u, ctx[0], ref)
        if isinstance(spec, ExpressionFactor):
            r = ca.vec(lower(ex.parse(spec.residual), env))
            sig, hinge = _sigmas(spec.sigma, r.shape[0]), False
        elif isinstance(spec, InequalityFactor):
            g = ca.vec(lower(ex.parse(spec.expr), env))
            parts, sig_parts = [], []
            for bound, sign in ((spec.upper, 1.0), (spec.lower, -1.0)):
                if bound is not None:
                    parts.append(ca.fmax(sign * (g - ca.DM(_sigmas(bound, g.shape[0]))), 0))
                    sig_parts.append(_sigmas(spec.sigma, g.shape[0]))
            r, sig, hinge = ca.vertcat(*parts), np.concatenate(sig_parts), True
        else:
            h = ca.vec(lower(ex.parse(spec.h), env))
            hdot = m.time_derivative(h, cols[0], u, ctx[0])
            r, sig, hinge = ca.fmax(-(hdot + spec.alpha * h), 0), np.array([spec.sigma]), True
        steps = self._steps(ca.depends_on(r, u), getattr(spec, "steps", "all"))
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
        return self._family(
            spec.type,
            r,
            cols,
            u,
            ctx,
            steps,
            noise,
            [(f"{spec.name}[{{k}}]", slice(0, r.shape[0]))],
            hinge=hinge,
            param_kind="context",
        )
