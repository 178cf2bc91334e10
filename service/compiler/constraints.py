"""The constraint families: control bounds (eq. 12), the distance CBF (eq. 19) and vCBF (eqs.
20-22), the geofence (Fig. 3b) and the generic expression, inequality and barrier factors, each
built from its constraint rows g by FamilyBuilder._constraint (soft hinge or hard augmented
Lagrangian row). None is hand-derived: every Jacobian is automatic differentiation."""

from __future__ import annotations

import casadi as ca
import gtsam
import numpy as np

from schemas import expressions as ex
from schemas.problem import (
    BarrierFactor,
    CbfFactor,
    ControlBoundsFactor,
    ExpressionFactor,
    GeofenceFactor,
    InequalityFactor,
    VcbfFactor,
)
from service.compiler.expressions import lower
from service.compiler.family_base import BIG, Family, FamilyBuilder, _sigmas
from service.compiler.params import ParamLayout


def context_slots(d: int) -> list[tuple[str, int]]:
    """The reference context's slots after `context.t` (d: the position's dimension, >= 1),
    as ReferenceTrajectory.context names them."""
    return [("position", d), ("velocity", d), ("yaw", 1)]


def moving_obstacle(layout: ParamLayout, prefix: str, d: int) -> tuple[ca.SX, ca.SX, ca.SX]:
    """A moving obstacle's slots: `<prefix>.centre` (d), `.velocity` (d), `.safe` (its safe
    distance, radius + margin), each written per step (service/parameters.py)."""
    return (
        layout.add(f"{prefix}.centre", d),
        layout.add(f"{prefix}.velocity", d),
        layout.add(f"{prefix}.safe", 1),
    )


class ConstraintFamilies(FamilyBuilder):
    def l1_rows(self, hinge: Family, weight: float, width: float) -> Family:
        """A soft hinge family's L1 (exact penalty) companion: per row of violation s (the
        hinge's own unwhitened rows, evaluated through its function) the least-squares row

            r = s sqrt(2 w / (delta (1 + sqrt(1 + (s/delta)^2)))),
            r^2 / 2 = w delta (sqrt(1 + (s/delta)^2) - 1),

        w s - w delta beyond delta (the exact penalty: a multiplier below w holds the row at
        the boundary, up to the smoothing) and w s^2 / (2 delta) inside it. Gauss-Newton needs a
        residual whose square is the cost: sqrt(2 w s) is one, but its slope is infinite at the
        boundary s = 0; this one's is sqrt(w / delta) there and shrinks as 1/sqrt(s) beyond.
        Its own family (kind "l1", whitening 1, not a hinge), so violations stay the hinge's
        rows; names "<hinge name>.l1[k]"."""
        cols, u, t = self._step_symbols((0, 1))
        layout = hinge.layout.like()  # the hinge's function reads the hinge's parameters
        args = [u if v.component is None else cols[v.offset][v.component] for v in hinge.variables]
        s = ca.fmax(hinge.fn(*args, layout.vector())[0], 0)  # a soft hinge's rows: violations
        q = ca.sqrt(1 + (s / width) ** 2)
        r = s * ca.sqrt(2 * weight / (width * (1 + q)))
        names = [(tpl.replace("[{k}]", ".l1[{k}]"), sl) for tpl, sl in hinge.names]
        return self._family(
            "l1", r, cols, u, layout, hinge.steps, gtsam.noiseModel.Unit.Create(hinge.rows),
            names, param_kind=hinge.param_kind, targets=list(hinge.targets),
            obstacles=list(hinge.obstacles), margins=list(hinge.margins), l1=(weight, width),
        )  # fmt: skip

    def control_bounds(self, spec: ControlBoundsFactor) -> Family:
        cols, u, t = self._step_symbols()
        m = self.model.m
        # an absent bound as ±BIG: finite, so no inf * 0 reaches a Jacobian
        lo, hi = np.clip(np.array(self.problem.control_box(), dtype=float), -BIG, BIG)
        steps = range(0, self.N)
        # the bounds are the kernel's runtime data (Family.constants): new bounds, same kernel
        layout = ParamLayout()
        lo_s, hi_s = layout.add("bounds.lo", m), layout.add("bounds.hi", m)
        constants = {"bounds.lo": lo, "bounds.hi": hi}
        if not spec.hard:
            # soft: one row per control element (at most one side is ever active)
            r = ca.fmax(u - hi_s, 0) + ca.fmax(lo_s - u, 0)
            noise = gtsam.noiseModel.Isotropic.Sigma(m, spec.sigma)
            names = [("control_bounds[{k}]", slice(0, m))]
            return self._constraint(
                "control_bounds", r, cols, u, layout, steps, noise, names, False, soft=r,
                constants=constants,
            )  # fmt: skip
        # hard: each side its own row u - max <= 0, min - u <= 0, so each has a multiplier >= 0
        g = ca.vertcat(u - hi_s, lo_s - u)
        noise = gtsam.noiseModel.Isotropic.Sigma(2 * m, spec.sigma)
        names = [("control_bounds[{k}]", slice(0, 2 * m))]
        return self._constraint(
            "control_bounds", g, cols, u, layout, steps, noise, names, True, constants=constants
        )

    def obstacles(self, spec: CbfFactor | VcbfFactor) -> Family | None:
        """Every obstacle's row at a step in one factor: they share the step's variables."""
        names = spec.obstacles or [o.name for o in self.problem.obstacles]
        if not names:
            return None
        by_name = {o.name: o for o in self.problem.obstacles}
        cols, u, t = self._step_symbols()
        d = self.problem.position_dim
        n = len(names)
        layout = ParamLayout()
        motion = self._motion(cols, u, t)
        gamma = spec.gamma if isinstance(spec, VcbfFactor) else None
        rows = []
        for name in names:
            c, vo, ds = moving_obstacle(layout, f"obstacle.{name}", d)
            cylinder = by_name[name].shape == "cylinder"
            rows.append(self._barrier_row(motion, c, vo, ds, spec.alpha, gamma, cylinder))
        g = ca.vertcat(*rows)
        steps = range(0, self.N) if isinstance(spec, VcbfFactor) else None
        noise = gtsam.noiseModel.Isotropic.Sigma(n, spec.sigma)
        templates = [
            (f"{spec.type}[{name}][{{k}}]", slice(i, i + 1)) for i, name in enumerate(names)
        ]
        return self._constraint(
            spec.type,
            g,
            cols,
            u,
            layout,
            steps,
            noise,
            templates,
            spec.hard,
            param_kind="obstacles",
            obstacles=names,
            margins=[spec.margin] * n,
        )

    def neighbours(self) -> Family | None:
        """The file's `neighbours:` as an obstacle family of `slots` moving obstacles (the rows
        of `obstacles`), each slot's centre, velocity and safe distance written per step from a
        neighbour's plan, and switched on or off by a parameter of its own (service/fleet):
        an off slot's row is exactly zero, as is one never written (zero parameters)."""
        spec = self.problem.neighbours
        if spec is None:
            return None
        cols, u, t = self._step_symbols()
        d = self.problem.position_dim
        n = spec.slots
        layout = ParamLayout()
        motion = self._motion(cols, u, t)
        gamma = spec.gamma if spec.gamma > 0 else None
        rows = []
        for i in range(n):
            c, vo, safe = moving_obstacle(layout, f"neighbour.{i}", d)
            on = layout.add(f"neighbour.{i}.on", 1)
            # an unwritten slot's safe distance is 0: bounded away from it so the off row is
            # 0 * (a finite row), never 0 * inf
            ds = ca.fmax(safe, 1e-3)
            row = self._barrier_row(motion, c, vo, ds, spec.alpha, gamma, False)
            rows.append(on * row)
        g = ca.vertcat(*rows)
        steps = range(0, self.N) if gamma is not None else None
        noise = gtsam.noiseModel.Isotropic.Sigma(n, spec.sigma)
        templates = [(f"neighbour[{i}][{{k}}]", slice(i, i + 1)) for i in range(n)]
        return self._constraint(
            "neighbour", g, cols, u, layout, steps, noise, templates, spec.hard,
            param_kind="neighbours",
        )  # fmt: skip

    def _motion(self, cols, u, t) -> tuple:
        """What every barrier row of a step reads: (columns, u, t, position, its velocity)."""
        m = self.model
        pts = m.points(cols[0])
        return cols, u, t, m.position_point(pts), m.position_velocity(pts, u, t)

    def _barrier_row(
        self, motion: tuple, c, vo, ds, alpha: float, gamma: float | None, cylinder: bool
    ):
        """g <= 0, the CBF condition of one moving obstacle (centre c, velocity vo, safe
        distance ds) at a step's `motion` (_motion): h(q, w) = 1/d_s - 1/|q| (eq. 19),
        + gamma n^T w for the vCBF (eqs. 20-22); dh/dt by AD along the relative motion q' = w,
        w' = p'' (p'' by AD along the dynamics; the obstacle's own acceleration is not
        predicted)."""
        m = self.model
        d = self.problem.position_dim
        cols, u, t, p, pdot = motion
        mask = np.ones(d)
        if cylinder and d == 3:
            mask[2] = 0.0  # a vertical cylinder: distances in the horizontal plane
        q = (p - c) * ca.DM(mask)
        w = (pdot - vo) * ca.DM(mask)
        qs, ws = ca.SX.sym("q", d), ca.SX.sym("w", d)
        ns = ca.fmax(ca.norm_2(qs), 1e-6)
        hs = 1 / ds - 1 / ns
        if gamma is not None:
            hs = hs + gamma * ca.dot(qs / ns, ws)
        hdot_s = ca.mtimes(ca.jacobian(hs, qs), ws)
        subs_from, subs_to = [qs, ws], [q, w]
        if gamma is not None:
            acs = ca.SX.sym("a", d)
            hdot_s = hdot_s + ca.mtimes(ca.jacobian(hs, ws), acs)
            acc = m.time_derivative(pdot, cols[0], u, t) * ca.DM(mask)
            subs_from, subs_to = [qs, ws, acs], [q, w, acc]
        h, hdot = ca.substitute([hs, hdot_s], subs_from, subs_to)
        return -(hdot + alpha * h)  # g <= 0: the CBF condition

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
            rows.append(-(hdot + spec.alpha * h))
        g = ca.vertcat(*rows)
        noise = gtsam.noiseModel.Isotropic.Sigma(len(rows), spec.sigma)
        templates = [(f"geofence[{j}][{{k}}]", slice(j, j + 1)) for j in range(len(rows))]
        return self._constraint(
            "geofence", g, cols, u, ParamLayout(), None, noise, templates, spec.hard
        )  # fmt: skip

    def generic(self, spec: ExpressionFactor | InequalityFactor | BarrierFactor) -> Family:
        m = self.model
        cols, u, t = self._step_symbols()
        d = max(self.problem.position_dim, 1)
        layout = ParamLayout()
        t_ctx = layout.add("context.t", 1)
        # the reference at the step's time, for the expression language's `ref.*`
        ref = {key: layout.add(f"context.{key}", n) for key, n in context_slots(d)}
        env = m.env(m.points(cols[0]), u, t_ctx, ref)
        equality = isinstance(spec, ExpressionFactor)
        if equality:
            g = ca.vec(lower(ex.parse(spec.residual), env))
            sig = _sigmas(spec.sigma, g.shape[0])
        elif isinstance(spec, InequalityFactor):
            e = ca.vec(lower(ex.parse(spec.expr), env))
            parts, sig_parts = [], []
            for bound, sign in ((spec.upper, 1.0), (spec.lower, -1.0)):
                if bound is not None:
                    parts.append(sign * (e - ca.DM(_sigmas(bound, e.shape[0]))))
                    sig_parts.append(_sigmas(spec.sigma, e.shape[0]))
            g, sig = ca.vertcat(*parts), np.concatenate(sig_parts)
        else:
            h = ca.vec(lower(ex.parse(spec.h), env))
            hdot = m.time_derivative(h, cols[0], u, t_ctx)
            g, sig = -(hdot + spec.alpha * h), np.array([spec.sigma])
        steps = self._steps(ca.depends_on(g, u), getattr(spec, "steps", "all"))
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
        names = [(f"{spec.name}[{{k}}]", slice(0, g.shape[0]))]
        return self._constraint(
            spec.type, g, cols, u, layout, steps, noise, names, spec.hard, equality,
            param_kind="context",
        )  # fmt: skip
