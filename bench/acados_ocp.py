"""A graphmpc Problem as an acados OCP: the symbols, the parameter layout and the AcadosOcp.

Built from the project's own symbolic model (service/compiler/model.py) and factor families
(service/compiler/families.py, the same Builder the IPOPT baseline calls, `augment=False`), so
the dynamics, weights, bounds and barriers are the very expressions graphmpc compiles.

The mapping, family by family:
  * state: per component the tangent increment δ_k of X_k = X̄_k ⊞ δ_k (X̄_k, the shifted
    previous plan, is a stage parameter, so SO3/SE3/SE2/SO2 stay on their groups exactly, as in
    bench/casadi_baseline.py), plus u_{k-1} when the problem has a control_rate factor;
  * dynamics: acados DISCRETE dynamics δ_{k+1} = X̄_{k+1} ⊟ step(X̄_k ⊞ δ_k, u_k, t_k), the
    model's own integrator (SymbolicModel.step, whose point zeroes the dynamics factor);
  * reference / terminal priors, control reference and control rate: NONLINEAR_LS rows with the
    factors' sigmas (cost 0.5 |r / σ|², graphmpc's least squares); the terminal factor (else the
    reference) at k = N, the reference at k = 1..N-1, u_ref at k = 0..N-1, the rate at 1..N-1;
  * control_bounds (soft or hard): hard box bounds on u;
  * cbf, vcbf, geofence, inequality, barrier (every hinge row max(a, 0)): the nonlinear
    constraint a <= 0; soft, with an L2 slack of weight 1/σ² (graphmpc's penalty exactly), hard
    (`hard: true`) without one;
  * expression: soft, its whitened rows in the least squares; hard, the equality r = 0.
A family's steps are gated by a per-stage parameter (1 on its steps, 0 elsewhere); a family on
step N goes to the terminal stage (the schema refuses a control-reading row there). Every family
the Builder makes reads one step's variables, so every factor type maps; one that connected two
steps (only the dynamics does, and it is the integrator) would be refused by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from bench.casadi_baseline import hinge_argument
from schemas.problem import Problem
from service.compiler.families import Builder, Family
from service.compiler.model import SymbolicModel

INF = 1e9  # an absent side of a nonlinear constraint (acados 0.2 has no infinity marker)


class UnsupportedError(ValueError):
    """The problem has a factor the acados mapping cannot express (the message names it)."""


def _sigmas(s: float | list[float], n: int) -> np.ndarray:
    return np.full(n, float(s)) if not isinstance(s, list) else np.asarray(s, dtype=float)


class Layout:
    """The stage parameter vector: named blocks and where each sits (the same for every stage)."""

    def __init__(self) -> None:
        self.blocks: list[ca.SX] = []
        self.slices: dict[object, slice] = {}
        self.size = 0

    def add(self, key: object, n: int) -> ca.SX:
        s = ca.SX.sym(f"p{len(self.blocks)}", n)
        self.blocks.append(s)
        self.slices[key] = slice(self.size, self.size + n)
        self.size += n
        return s

    def vector(self) -> ca.SX:
        return ca.vertcat(*self.blocks)


@dataclass
class Rows:
    """Constraint rows h with their bounds and which of them are soft (slack weight per row)."""

    h: list[ca.SX] = field(default_factory=list)
    lower: list[float] = field(default_factory=list)
    upper: list[float] = field(default_factory=list)
    soft: list[tuple[int, float]] = field(default_factory=list)  # (row, 1/σ²)
    # barrier families' rows and their family's first step (the bench's violation figure)
    barrier: list[tuple[int, int]] = field(default_factory=list)

    def add(self, h: ca.SX, lo: float, hi: float, weight: float | None, first: int | None) -> None:
        if weight is not None:
            self.soft.append((len(self.h), weight))
        if first is not None:
            self.barrier.append((len(self.h), first))
        self.h.append(h)
        self.lower.append(lo)
        self.upper.append(hi)


BARRIER_KINDS = ("cbf", "vcbf", "geofence", "barrier", "inequality")


class AcadosProblem:
    """The symbolic OCP of one problem (no acados import: `ocp()` builds the AcadosOcp)."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.N, self.dt = problem.horizon.steps, problem.horizon.dt
        self.model = model = SymbolicModel(problem)
        self.manifolds = mans = model.manifolds
        self.components = comps = list(problem.state)
        self.m = m = problem.control_dim
        self.families = Builder(problem, model, augment=False).from_factors()
        self.rate = problem.factor("control_rate")
        P = self.layout = Layout()
        t = P.add("t", 1)
        self.data_slices, i = {}, 0  # each component's rows in a stacked data column
        for c in comps:
            self.data_slices[c] = slice(i, i + mans[c].data)
            i += mans[c].data
        self.D = i
        xbar_all, xnext_all = P.add("xbar", self.D), P.add("xnext", self.D)
        xbar = {c: xbar_all[sl] for c, sl in self.data_slices.items()}
        xnext = {c: xnext_all[sl] for c, sl in self.data_slices.items()}
        delta = {c: ca.SX.sym(f"d_{c}", mans[c].dim) for c in comps}
        u = ca.SX.sym("u", m)
        uprev = ca.SX.sym("uprev", m) if self.rate is not None else ca.SX(0, 1)
        self.x = ca.vertcat(*delta.values(), uprev)
        self.u = u
        self.nx = int(self.x.shape[0])
        self.ndelta = self.nx - int(uprev.shape[0])
        points = {c: mans[c].sym_retract(mans[c].value(xbar[c]), delta[c]) for c in comps}
        cols = {c: mans[c].sym_data(points[c]) for c in comps}
        nxt = model.step(points, u, t, self.dt)
        rows = [mans[c].sym_local(mans[c].value(xnext[c]), nxt[c]) for c in comps]
        self.dynamics = ca.vertcat(*rows, *([u] if self.rate is not None else []))
        # numeric maps on stacked data columns: X̄ ⊞ δ for all N + 1 stages at once, one step
        dvec = ca.vertcat(*delta.values())
        moved = ca.Function("retract", [xbar_all, dvec], [ca.vertcat(*cols.values())])
        bars, deltas = (
            ca.SX.sym("xbars", self.D, self.N + 1),
            ca.SX.sym("ds", dvec.shape[0], self.N + 1),
        )
        self.retract = ca.Function(
            "acados_retract", [bars, deltas], [moved.map(self.N + 1)(bars, deltas)]
        )
        xs = ca.SX.sym("xs", self.D)
        pts = {c: mans[c].value(xs[sl]) for c, sl in self.data_slices.items()}
        after = model.step(pts, u, t, self.dt)
        stepped = ca.vertcat(*[mans[c].sym_data(after[c]) for c in comps])
        self.step = ca.Function("acados_step", [xs, u, t], [stepped])
        y, y_e = self._least_squares(points, u, uprev)
        self.stage, self.terminal = Rows(), Rows()
        self.gates: list[tuple[Family, int]] = []  # (family, its gate's index in p)
        ctx = None
        # the reference context's slots, as every generic family reads them (none augmented)
        self.context_layout = next(
            (f.layout for f in self.families if f.param_kind == "context"), None
        )
        if self.context_layout is not None:
            ctx = P.add("ctx", self.context_layout.size)
        self.obstacle_blocks: list[int] = []  # families whose obstacle block is in p
        for i, fam in enumerate(self.families):
            if fam.kind in ("dynamics", "control_bounds"):
                continue  # the integrator; box bounds
            if any(v.offset != 0 for v in fam.variables):  # an acados stage sees x_k, u_k only
                raise UnsupportedError(f"factor {fam.names[0][0]!r}: connects two steps")
            gate = P.add(("gate", i), 1)
            self.gates.append((fam, P.slices[("gate", i)].start))
            args = []
            for v in fam.variables:
                args.append(u if v.component is None else cols[v.component])
            if fam.param_kind == "time":
                args.append(t)
            elif fam.param_kind == "context":
                args.append(ctx)
            elif fam.param_kind == "obstacles":
                args.append(P.add(("obs", i), fam.params))
                self.obstacle_blocks.append(i)
            else:
                args.append(ca.SX(fam.params, 1))
            r = fam.fn.call(args)[0]
            targets = []
            if any(k < self.N for k in fam.steps):
                targets.append((self.stage, y))
            if self.N in fam.steps:
                targets.append((self.terminal, y_e))
            for rows, lsq in targets:
                self._family_rows(fam, r, gate, rows, lsq, u, rows is self.terminal)
        self.y, self.y_e = ca.vertcat(*y), ca.vertcat(*y_e)
        self.p = P.vector()
        # the constraint rows' values, numerically (the bench's first-step violation figure)
        h = ca.vertcat(*self.stage.h) if self.stage.h else ca.SX(0, 1)
        self.h_fn = ca.Function("h", [self.x, u, self.p], [h])
        h_e = ca.vertcat(*self.terminal.h) if self.terminal.h else ca.SX(0, 1)
        self.h_e_fn = ca.Function("h_e", [self.x, self.p], [h_e])

    # ------------------------------------------------------------------- least squares
    def _least_squares(self, points, u, uprev) -> tuple[list[ca.SX], list[ca.SX]]:
        problem, mans, P = self.problem, self.manifolds, self.layout
        ref, term = problem.factor("reference"), problem.factor("terminal")
        y: list[ca.SX] = []
        y_e: list[ca.SX] = []
        targeted = list(dict.fromkeys([*(ref.sigma if ref else {}), *(term.sigma if term else {})]))
        goal = {c: P.add(("target", c), mans[c].data) for c in targeted}
        self.targeted = targeted
        for spec, out in ((ref, y), (term or ref, y_e)):
            if spec is None:
                continue
            for c, s in spec.sigma.items():
                e = mans[c].sym_local(mans[c].value(goal[c]), points[c])
                out.append(e / ca.DM(_sigmas(s, mans[c].dim)))
        cref = problem.factor("control_reference")
        self.has_uref = cref is not None
        if cref is not None:
            uref = P.add("uref", self.m)
            y.append((u - uref) / ca.DM(_sigmas(cref.sigma, self.m)))
        if self.rate is not None:
            on = P.add("rate_on", 1)
            y.append(on * (u - uprev) / ca.DM(_sigmas(self.rate.sigma, self.m)))
        return y, y_e

    def _family_rows(self, fam: Family, r, gate, rows: Rows, lsq: list, u, terminal: bool) -> None:
        W = np.asarray(fam.whiten, dtype=float)
        if terminal:  # the terminal stage has no u: every row here reads states only
            r = ca.substitute(r, u, ca.DM.zeros(u.shape[0]))
        # a family's first step is on the terminal stage only if it has no other
        on_first = not terminal or fam.steps.start == self.N
        barrier = fam.steps.start if fam.kind in BARRIER_KINDS and on_first else None
        if fam.hard and fam.equality:
            for j in range(fam.rows):
                rows.add(gate * r[j], 0.0, 0.0, None, barrier)
        elif fam.hinge:
            for j in range(fam.rows):
                a = hinge_argument(r[j])
                if a is None:  # not a plain hinge: graphmpc's penalty row itself
                    lsq.append(gate * W[j, j] * r[j])
                    continue
                rows.add(gate * a, -INF, 0.0, None if fam.hard else W[j, j] ** 2, barrier)
        else:
            lsq.append(gate * ca.mtimes(ca.DM(W), r))

    # ------------------------------------------------------------------------ bounds
    def control_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indices, lower, upper) of the finite control bounds, if a control_bounds factor."""
        if self.problem.factor("control_bounds") is None:
            return np.zeros(0, int), np.zeros(0), np.zeros(0)
        lo, hi = np.full(self.m, -np.inf), np.full(self.m, np.inf)
        i = 0
        for spec in self.problem.controls.values():
            if spec.min is not None:
                lo[i : i + spec.dim] = spec.min
            if spec.max is not None:
                hi[i : i + spec.dim] = spec.max
            i += spec.dim
        idx = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
        return idx, np.maximum(lo[idx], -INF), np.minimum(hi[idx], INF)

    # ---------------------------------------------------------------------------- ocp
    def ocp(self, at, name: str, mode: str, export_dir: str, options: dict | None = None):
        """The AcadosOcp (`at`: the acados_template module); mode realtime (SQP_RTI) | converge
        (SQP to tol 1e-4, at most 50 iterations); `options`: AcadosOcpOptions fields to override."""
        model = at.AcadosModel()
        model.name = name
        model.x, model.u, model.p = self.x, self.u, self.p
        model.disc_dyn_expr = self.dynamics
        model.cost_y_expr, model.cost_y_expr_e = self.y, self.y_e
        ocp = at.AcadosOcp(acados_path=at.utils.get_acados_path())
        ocp.model = model
        ocp.dims.N = self.N
        ocp.cost.cost_type = "NONLINEAR_LS"
        ocp.cost.cost_type_e = "NONLINEAR_LS"
        ny, ny_e = int(self.y.shape[0]), int(self.y_e.shape[0])
        ocp.cost.W, ocp.cost.yref = np.eye(ny), np.zeros(ny)
        ocp.cost.W_e, ocp.cost.yref_e = np.eye(ny_e), np.zeros(ny_e)
        for rows, suffix in ((self.stage, ""), (self.terminal, "_e")):
            if not rows.h:
                continue
            setattr(model, f"con_h_expr{suffix}", ca.vertcat(*rows.h))
            setattr(ocp.constraints, f"lh{suffix}", np.array(rows.lower))
            setattr(ocp.constraints, f"uh{suffix}", np.array(rows.upper))
            if rows.soft:
                idx = np.array([j for j, _ in rows.soft])
                w = np.array([w for _, w in rows.soft])
                setattr(ocp.constraints, f"idxsh{suffix}", idx)
                # acados' slack cost 0.5 Z s² + z s per side: Z = 1/σ² is graphmpc's hinge
                for side in ("Zl", "Zu"):
                    setattr(ocp.cost, f"{side}{suffix}", w)
                for side in ("zl", "zu"):
                    setattr(ocp.cost, f"{side}{suffix}", np.zeros(len(w)))
        idx, lo, hi = self.control_bounds()
        if idx.size:
            ocp.constraints.idxbu, ocp.constraints.lbu, ocp.constraints.ubu = idx, lo, hi
        ocp.constraints.x0 = np.zeros(self.nx)
        ocp.parameter_values = np.zeros(self.layout.size)
        o = ocp.solver_options
        o.tf = self.N * self.dt
        o.integrator_type = "DISCRETE"
        o.qp_solver = "PARTIAL_CONDENSING_HPIPM"
        o.hessian_approx = "GAUSS_NEWTON"
        o.nlp_solver_type = "SQP_RTI" if mode == "realtime" else "SQP"
        o.nlp_solver_max_iter = 50
        o.tol = 1e-4
        o.qp_solver_warm_start = 1
        o.print_level = 0
        for k, v in (options or {}).items():
            setattr(o, k, v)
        ocp.code_export_directory = export_dir
        return ocp
