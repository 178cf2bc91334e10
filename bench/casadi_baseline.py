"""CasADi + IPOPT nonlinear MPC on the very same problem as graphmpc (`graphmpc bench --baseline
casadi`), generated from the same expressions for any model.

What is the same as graphmpc's compiled graph (service/graph.py, service/compiler):
  * horizon N, dt; the reference window (ReferenceTrajectory.window), its feed-forward controls
    (ReferenceTrajectory.controls) and the generic factors' context (ReferenceTrajectory.context);
    obstacle predictions (ObstacleField.predict);
  * every factor's residual: the families of service/compiler/families.py (dynamics, cbf, vcbf,
    geofence, expression, inequality, barrier) are built by the same Builder from the same
    SymbolicModel, and their single-step functions `family.fn` are called on the NLP's symbols
    (output 0, the residual rows);
  * the least-squares terms with the same weights, 0.5 |W r|^2: reference and terminal priors
    as x ⊟ x_ref = Log(x_ref⁻¹ x) per targeted component with their sigmas (k = 1..N, or 1..N-1
    with the terminal term at N), control reference (k = 0..N-1) and control rate (k = 1..N-1),
    each user `expression` factor whitened by its family's `whiten`.

What differs, on purpose (this is the textbook NMPC transcription):
  * the dynamics family's rows are hard equality constraints (multiple shooting) and x_0 is a
    parameter, not the eq. (11) / P_0 priors; control bounds are IPOPT box bounds (when the
    problem has a control_bounds factor), not the eq. (12) hinge;
  * every hinge family row max(a, 0) (cbf, vcbf, geofence, inequality, barrier) is the hard
    inequality a <= 0 where graphmpc penalises (max(a, 0) / sigma)^2 (or, `hard: true`, enforces
    it by augmented Lagrangian); `a` is read off the family's own expression graph (its top node
    is fmax(a, 0): the families are built without their multiplier parameters); a `hard: true`
    expression factor is the equality r = 0; a hinge with an `l1` option is soft by the file's
    word: always slacked as `soft_barriers` does, its L1 cost w delta (sqrt(1 + (s/delta)^2) - 1)
    on the slack (acados' slacked constraint), and its L1 family (kind "l1") left out;
  * states live on their manifolds through tangent increments: X_k = X̄_k ⊞ δ_k with X̄_k, the
    linearisation point, a parameter (the shifted previous solution or the cold-start rollout)
    and δ_k the decision variable, via each manifold's exact `sym_retract`. Any group works
    (R<n>, SO2, SE2, SO3, SE3); no quaternion norm constraint is needed;
  * IPOPT with exact Hessians (CasADi SX AD) solves each tick to tol (not a fixed iteration
    count). service.compiler.lie keeps every branch's derivative finite at θ = 0, where every
    warm start sits (δ = 0), so reverse-mode AD (IPOPT's gradient and Hessian) is NaN-free.

Options: `soft_barriers=True` replaces each hard hinge constraint by a slack s >= 0, a - s <= 0
with cost 0.5 (s / sigma)^2, which is graphmpc's hinge exactly (same objective, different
solver); `jit=True` compiles the NLP functions with gcc at build time. The warm start shifts the
previous primal and dual solution by round((t - t_prev) / dt) steps (X̄ re-centred on the shifted
solution, so δ restarts at 0) and rolls the model on under the held last control for the new
tail; a first solve (or one after `reset()`) starts from the rollout of the reference's
feed-forward controls, as graphmpc does.

Run `python -m bench.casadi_loop problems/circle.yaml --ticks 200` for a closed-loop timing.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from schemas.messages import ObstacleUpdate
from schemas.problem import (
    ControlRateFactor,
    ControlReferenceFactor,
    Problem,
    ReferenceFactor,
    TerminalFactor,
)
from service.compiler.families import Builder
from service.compiler.model import SymbolicModel
from service.errors import InputError
from service.obstacles import ObstacleField
from service.reference import ReferenceTrajectory
from service.wire import parse_state

IPOPT_STATUS = {
    "Solve_Succeeded": "converged",
    "Solved_To_Acceptable_Level": "acceptable",
    "Maximum_Iterations_Exceeded": "max_iterations",
    "Maximum_CpuTime_Exceeded": "deadline",
    "Maximum_WallTime_Exceeded": "deadline",
    "Infeasible_Problem_Detected": "infeasible",
}
# statuses whose controls are IPOPT's iterate (as graphmpc's OK_STATUSES: usable, maybe inexact)
OK_STATUSES = ("converged", "acceptable", "max_iterations", "deadline")


@dataclass
class BaselineResult:
    """One tick of the baseline, shaped like the parts of a graphmpc Solution the bench uses."""

    controls: np.ndarray  # (N, m), u_0..u_{N-1} stacked in the model's order
    states: list[dict[str, list[float]]]  # x_0..x_N in wire form (SO3 quaternion w >= 0)
    status: str  # converged | acceptable | max_iterations | deadline | infeasible | failed | ...
    iterations: int
    solve_ms: float  # wall time of the whole solve() call
    ipopt_ms: float = 0.0  # IPOPT's own wall time (inside solve_ms)
    cost: float | None = None  # the NLP objective at the solution
    message: str = ""  # IPOPT's return_status, or why there was no solve
    control_names: list[tuple[str, int]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """A usable control: IPOPT converged or stopped at its iteration / wall-time cap."""
        return self.status in OK_STATUSES

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "acceptable")

    def control(self, k: int = 0) -> dict[str, list[float]]:
        """u_k keyed by control name, as Solution.controls[k]."""
        out, i = {}, 0
        for name, dim in self.control_names:
            out[name] = [float(x) for x in self.controls[k, i : i + dim]]
            i += dim
        return out


# ------------------------------------------------------------------------------- helpers


def hinge_argument(e: ca.SX) -> ca.SX | None:
    """a of a hinge row fmax(a, 0) (or fmax(0, a)); None if the row is not of that form."""
    if e.is_op(ca.OP_FMAX) and e.n_dep() == 2:
        x, y = e.dep(0), e.dep(1)
        if y.is_zero():
            return x
        if x.is_zero():
            return y
    return None


def _sigmas(s: float | list[float], n: int) -> np.ndarray:
    return np.full(n, float(s)) if not isinstance(s, list) else np.asarray(s, dtype=float)


class _Parameters:
    """The NLP's parameter vector: named symbol blocks and where each sits."""

    def __init__(self) -> None:
        self.symbols: list[ca.SX] = []
        self.slices: dict[object, slice] = {}
        self.size = 0

    def add(self, key: object, n: int, name: str) -> ca.SX:
        s = ca.SX.sym(name, n)
        self.symbols.append(s)
        self.slices[key] = slice(self.size, self.size + n)
        self.size += n
        return s

    def vector(self) -> ca.SX:
        return ca.vertcat(*self.symbols) if self.symbols else ca.SX(0, 1)


# ---------------------------------------------------------------------------------- the MPC


def ipopt_options(
    max_iter: int = 100,
    tol: float = 1e-4,
    acceptable_tol: float = 1e-3,
    linear_solver: str = "mumps",
    max_wall_time: float | None = None,
) -> dict:
    opts = {
        "print_level": 0,
        "sb": "yes",
        "linear_solver": linear_solver,
        "max_iter": max_iter,
        "tol": tol,
        "acceptable_tol": acceptable_tol,
        "acceptable_iter": 3,
        "acceptable_constr_viol_tol": 1e-4,
        "constr_viol_tol": 1e-6,
        "mu_strategy": "adaptive",
        "warm_start_init_point": "yes",
        "warm_start_bound_push": 1e-6,
        "warm_start_bound_frac": 1e-6,
        "warm_start_slack_bound_push": 1e-6,
        "warm_start_slack_bound_frac": 1e-6,
        "warm_start_mult_bound_push": 1e-6,
        "hessian_approximation": "exact",
    }
    if max_wall_time is not None:
        opts["max_wall_time"] = max_wall_time
    return opts


class CasadiMpc:
    """Multiple-shooting NMPC of a graphmpc Problem, built once; one IPOPT solve per tick.

    Decision vector: u_0..u_{N-1}, the tangent increments δ_1..δ_N per state component (X_k =
    X̄_k ⊞ δ_k) and, with soft_barriers, one slack per hinge row. Parameters: t_0, X̄_0..X̄_N
    (X̄_0 = x_0), the reference targets, u_ref, the context rows and the obstacle predictions.
    Constraints: the dynamics family's rows = 0 per step, every hinge row's argument <= 0.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        max_iter: int = 100,
        tol: float = 1e-4,
        acceptable_tol: float = 1e-3,
        linear_solver: str = "mumps",
        dual_warm_start: bool = True,
        jit: bool = False,
        jit_flags: tuple[str, ...] = ("-O1",),
        soft_barriers: bool = False,
        ipopt: dict | None = None,
    ):
        self.problem = problem
        self.N = N = problem.horizon.steps
        self.dt = dt = problem.horizon.dt
        self.components = comps = list(problem.state)
        self.control_names = [(name, spec.dim) for name, spec in problem.controls.items()]
        self.m = m = problem.control_dim
        self.reference = ReferenceTrajectory.compiled(problem)  # as graphmpc's, generated
        self.obstacles = ObstacleField(problem.obstacles)
        self.dual_warm_start = dual_warm_start
        self._previous: dict | None = None
        self.model = model = SymbolicModel(problem)
        self.families = fams = Builder(problem, model, augment=False).from_factors()
        self.manifolds = mans = model.manifolds
        self._build(fams, mans, comps, N, dt, m, soft_barriers)
        self._solver(max_iter, tol, acceptable_tol, linear_solver, jit, jit_flags, ipopt)

    # ------------------------------------------------------------------------------ build
    def _build(self, fams, mans, comps, N, dt, m, soft_barriers) -> None:
        problem, model = self.problem, self.model
        P = self._params = _Parameters()
        T0 = P.add("t0", 1, "t0")
        XB = [
            {c: P.add(("xbar", k, c), mans[c].data, f"xbar{k}_{c}") for c in comps}
            for k in range(N + 1)
        ]
        U = [ca.SX.sym(f"u{k}", m) for k in range(N)]
        D = [None] + [
            {c: ca.SX.sym(f"d{k}_{c}", mans[c].dim) for c in comps} for k in range(1, N + 1)
        ]
        points = [model.points(XB[0])]
        for k in range(1, N + 1):
            points.append(
                {c: mans[c].sym_retract(mans[c].value(XB[k][c]), D[k][c]) for c in comps}  # type: ignore[index]
            )
        cols = [XB[0]] + [
            {c: mans[c].sym_data(points[k][c]) for c in comps} for k in range(1, N + 1)
        ]

        # ---- least squares: reference / terminal priors, control reference and rate
        least_squares = 0
        # horizon.cost_scaling: dt weighs the stage terms (k < N) dt times, as the families'
        # whitening does (FamilyBuilder.cost_scaled); the terminal step as written
        stage = dt if problem.horizon.cost_scaling == "dt" else 1.0
        ref: ReferenceFactor | None = problem.factor("reference")
        term: TerminalFactor | None = problem.factor("terminal")
        self._ref_slots: list[tuple[int, str]] = []
        for k in range(1, N + 1):
            spec = term if (k == N and term is not None) else ref
            if spec is None:
                continue
            for c, s in spec.sigma.items():
                target = P.add(("ref", k, c), mans[c].data, f"ref{k}_{c}")
                self._ref_slots.append((k, c))
                e = mans[c].sym_local(mans[c].value(target), points[k][c])
                weight = stage if k < N else 1.0
                least_squares += 0.5 * weight * ca.sumsqr(e / ca.DM(_sigmas(s, mans[c].dim)))
        cref: ControlReferenceFactor | None = problem.factor("control_reference")
        self._has_uref = cref is not None
        if cref is not None:
            sig = ca.DM(_sigmas(cref.sigma, m))
            for k in range(N):
                uref = P.add(("uref", k), m, f"uref{k}")
                least_squares += 0.5 * stage * ca.sumsqr((U[k] - uref) / sig)
        rate: ControlRateFactor | None = problem.factor("control_rate")
        if rate is not None:
            sig = ca.DM(_sigmas(rate.sigma, m))
            for k in range(1, N):
                least_squares += 0.5 * ca.sumsqr((U[k] - U[k - 1]) / sig)

        # ---- the families on the NLP's symbols
        ctx = {}
        # the reference context's slots, as every generic family reads them (none augmented)
        self._context = next((f.layout for f in fams if f.param_kind == "context"), None)
        if self._context is not None:
            ctx = {k: P.add(("ctx", k), self._context.size, f"ctx{k}") for k in range(N + 1)}
        self._obstacle_slots: list[tuple[int, int]] = []  # (family, step)
        penalty = 0
        g, lbg, ubg = [], [], []
        self.g_names: list[str] = []
        g_keys: list[tuple[object, int]] = []  # per row: (what, step), for the dual shift
        slacks, slack_keys, slack_cost = [], [], 0
        for i, fam in enumerate(fams):
            if fam.kind in ("control_bounds", "l1"):
                continue  # box bounds on u; an L1 row is its hinge's slack cost (below)
            W = np.asarray(fam.whiten)
            row_names = ["?"] * fam.rows
            for k in fam.steps:
                for template, sl in fam.names:
                    for j in range(sl.start, sl.stop):
                        row_names[j] = template.format(k=k)
                args: list[ca.SX] = []
                for v in fam.variables:
                    args.append(U[k] if v.component is None else cols[k + v.offset][v.component])
                if fam.param_kind == "time":
                    args.append(T0 + k * dt)
                elif fam.param_kind == "context":
                    args.append(ctx[k])
                elif fam.param_kind == "obstacles":
                    args.append(P.add(("obs", i, k), fam.params, f"obs{i}_{k}"))
                    self._obstacle_slots.append((i, k))
                else:
                    args.append(ca.SX(fam.params, 1))
                r = fam.fn.call(args)[0]
                if fam.kind == "dynamics" or (fam.hard and fam.equality):
                    g.append(r)
                    lbg += [0.0] * fam.rows
                    ubg += [0.0] * fam.rows
                    self.g_names += row_names
                    g_keys += [((i, j), k) for j in range(fam.rows)]
                elif fam.hinge:
                    for j in range(fam.rows):
                        a = hinge_argument(r[j])
                        if a is None:  # not a plain hinge: graphmpc's penalty itself
                            penalty += 0.5 * (W[j, j] * r[j]) ** 2
                            continue
                        # a hinge with an l1 option is soft by the file's word: slacked,
                        # with its L1 cost on the slack (acados' soft constraint, zl and Zl)
                        if (soft_barriers and not fam.hard) or fam.l1 is not None:
                            s = ca.SX.sym(f"s{i}_{j}_{k}")
                            slacks.append(s)
                            slack_keys.append(((i, j), k))
                            slack_cost += 0.5 * (W[j, j] * s) ** 2
                            if fam.l1 is not None:
                                l1w, l1d = fam.l1
                                slack_cost += l1w * l1d * (ca.sqrt(1 + (s / l1d) ** 2) - 1)
                            a = a - s
                        g.append(a)
                        lbg.append(-math.inf)
                        ubg.append(0.0)
                        self.g_names.append(row_names[j])
                        g_keys.append(((i, j), k))
                else:
                    penalty += 0.5 * ca.sumsqr(ca.mtimes(ca.DM(W), r))

        # ---- decision vector: [u_0..u_{N-1}, δ_1..δ_N, slacks]
        deltas = [D[k][c] for k in range(1, N + 1) for c in comps]  # type: ignore[index]
        w = ca.vertcat(*U, *deltas, *slacks)
        self.n_u, self.n_delta, self.ns = N * m, sum(int(x.shape[0]) for x in deltas), len(slacks)
        self.n_w = int(w.shape[0])
        lo_u, hi_u = np.full(m, -np.inf), np.full(m, np.inf)
        if problem.factor("control_bounds") is not None:
            i = 0
            for spec_c in problem.controls.values():
                if spec_c.min is not None:
                    lo_u[i : i + spec_c.dim] = spec_c.min
                if spec_c.max is not None:
                    hi_u[i : i + spec_c.dim] = spec_c.max
                i += spec_c.dim
        self.u_lo, self.u_hi = lo_u, hi_u
        self.lbx = np.concatenate(
            [np.tile(lo_u, N), np.full(self.n_delta, -np.inf), np.zeros(self.ns)]
        )
        self.ubx = np.concatenate([np.tile(hi_u, N), np.full(self.n_delta + self.ns, np.inf)])
        self.lbg, self.ubg = np.array(lbg, float), np.array(ubg, float)
        self.n_g = len(lbg)
        self._g_shift = _Shift(g_keys)
        self._slack_shift = _Shift(slack_keys)

        Pv = P.vector()
        self.np = P.size
        self._nlp = {
            "x": w,
            "p": Pv,
            "f": least_squares + penalty + slack_cost,
            "g": ca.vertcat(*g),
        }
        self._cost = ca.Function("cost", [w, Pv], [least_squares])
        self._g = ca.Function("g", [w, Pv], [self._nlp["g"]])
        state_cols = [cols[k][c] for k in range(1, N + 1) for c in comps]
        self._states = ca.Function("states", [w, Pv], [ca.vertcat(*state_cols)])
        # the model's discrete step, numerically: rollouts for the initial guess
        xs = model.columns("x")
        us, ts = ca.SX.sym("u", m), ca.SX.sym("t")
        nxt = model.step(model.points(xs), us, ts, dt)
        self._step_fn = ca.Function(
            "step", [*xs.values(), us, ts], [mans[c].sym_data(nxt[c]) for c in comps]
        )

    def _solver(self, max_iter, tol, acceptable_tol, linear_solver, jit, jit_flags, ipopt) -> None:
        cfg = self.problem.solver
        wall = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None
        opts: dict = {"ipopt": ipopt_options(max_iter, tol, acceptable_tol, linear_solver, wall)}
        if ipopt:
            opts["ipopt"].update(ipopt)
        opts["print_time"] = False
        opts["record_time"] = True
        opts["calc_lam_p"] = False
        opts["error_on_fail"] = False
        if jit:
            opts["jit"] = True
            opts["compiler"] = "shell"
            opts["jit_options"] = {"flags": list(jit_flags), "verbose": False}
        self.solver = ca.nlpsol("graphmpc_baseline", "ipopt", self._nlp, opts)

    # ------------------------------------------------------------------------------ inputs
    def set_obstacles(self, updates: list[ObstacleUpdate]) -> None:
        self.obstacles.apply(updates)

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from a rollout of the reference."""
        self._previous = None

    def step(self, x: dict[str, np.ndarray], u: np.ndarray, t: float) -> dict[str, np.ndarray]:
        """The model's discrete step (its integrator) on numeric points."""
        out = self._step_fn(*[self.manifolds[c].to_data(x[c]) for c in self.components], u, t)
        if len(self.components) == 1:
            out = [out]
        return {
            c: self.manifolds[c].from_data(np.asarray(o, float).ravel())
            for c, o in zip(self.components, out, strict=True)
        }

    # ------------------------------------------------------------------------------- solve
    def solve(
        self,
        state: dict[str, list[float]],
        t: float = 0.0,
        obstacles: list[ObstacleUpdate] | None = None,
        reference: list[dict[str, list[float]]] | None = None,
    ) -> BaselineResult:
        """One tick from x_0 = state at time t; `obstacles` and `reference` override as graphmpc's
        Solver.solve (this solve only). A NaN/inf state gives status invalid_state."""
        start = time.perf_counter()
        N, dt = self.N, self.dt
        try:
            x0 = parse_state(self.problem, state)
        except InputError as e:
            if e.code != "non_finite":
                raise
            return self._failed("invalid_state", e.message, start)
        if reference is not None:
            ref_states = self._parse_reference(reference)
        else:
            ref_states = self.reference.window(t, dt, N + 1)
        ref_controls = self.reference.controls(ref_states, dt)
        xbar, w0, lam_g0, lam_x0 = self._initial_guess(x0, t, ref_controls)
        params = self._parameters(t, xbar, ref_states, ref_controls, obstacles)
        args = {"x0": w0, "p": params, "lbx": self.lbx, "ubx": self.ubx}
        args["lbg"], args["ubg"] = self.lbg, self.ubg
        if self.dual_warm_start:
            args["lam_g0"] = lam_g0
            args["lam_x0"] = lam_x0
        try:
            sol = self.solver(**args)
        except RuntimeError as e:  # evaluation errors surface here
            self._previous = None
            return self._failed("failed", str(e).splitlines()[0], start)
        stats = self.solver.stats()
        raw = str(stats.get("return_status", "unknown"))
        status = IPOPT_STATUS.get(raw, "failed")
        w = np.asarray(sol["x"], float).ravel()
        if not np.all(np.isfinite(w)):
            w, status = w0, "failed"
        states = self._points(w, params, x0)
        U = w[: self.n_u].reshape(N, self.m)
        if status in OK_STATUSES:
            self._previous = {
                "t": t,
                "states": states,
                "u": U.copy(),
                "slacks": w[self.n_u + self.n_delta :].copy(),
                "lam_g": np.asarray(sol["lam_g"], float).ravel(),
                "lam_x": np.asarray(sol["lam_x"], float).ravel(),
            }
        else:
            self._previous = None
        f = float(sol["f"])
        return BaselineResult(
            controls=np.clip(U, self.u_lo, self.u_hi),
            states=[
                {c: self.manifolds[c].codec.encode(x[c]) for c in self.components} for x in states
            ],
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            solve_ms=(time.perf_counter() - start) * 1000.0,
            ipopt_ms=float(stats.get("t_wall_total", 0.0)) * 1000.0,
            cost=f if math.isfinite(f) else None,
            message=raw,
            control_names=self.control_names,
        )

    # --------------------------------------------------------------------------- internals
    def _points(self, w: np.ndarray, params: np.ndarray, x0: dict) -> list[dict]:
        """X_k = X̄_k ⊞ δ_k as numeric points, k = 0..N (evaluated by the NLP's own map)."""
        flat = np.asarray(self._states(w, params), float).ravel()
        out, i = [x0], 0
        for _ in range(self.N):
            x = {}
            for c in self.components:
                n = self.manifolds[c].data
                x[c] = self.manifolds[c].from_data(flat[i : i + n])
                i += n
            out.append(x)
        return out

    def _parse_reference(self, reference: list[dict[str, list[float]]]) -> list[dict]:
        if len(reference) != self.N + 1:
            raise InputError("invalid_request", f"reference needs {self.N + 1} states", "reference")
        return [parse_state(self.problem, r, f"reference[{k}]") for k, r in enumerate(reference)]

    def _parameters(self, t, xbar, ref_states, ref_controls, overrides) -> np.ndarray:
        P = np.zeros(self._params.size)
        sl = self._params.slices
        P[sl["t0"]] = t
        for k, x in enumerate(xbar):
            for c in self.components:
                P[sl[("xbar", k, c)]] = self.manifolds[c].to_data(x[c])
        for k, c in self._ref_slots:
            P[sl[("ref", k, c)]] = self.manifolds[c].to_data(ref_states[k][c])
        if self._has_uref:
            for k in range(self.N):
                P[sl[("uref", k)]] = ref_controls[k]
        if ("ctx", 0) in sl:
            context = self.reference.context(t, self.dt, self.N + 1)
            for k in range(self.N + 1):
                P[sl[("ctx", k)]] = self._context.pack({n: v[..., k] for n, v in context.items()})
        if self._obstacle_slots:
            fld = self.obstacles
            if overrides:
                fld = ObstacleField(self.problem.obstacles)
                fld.tracks = {n: type(tr)(**vars(tr)) for n, tr in self.obstacles.tracks.items()}
                fld.apply(overrides)
            predicted = fld.predict(t, self.dt, self.N + 1)
            for i, k in self._obstacle_slots:
                fam = self.families[i]
                slots = {}
                for name, margin in zip(fam.obstacles, fam.margins, strict=True):
                    pos, vel = predicted[name]
                    slots[f"obstacle.{name}.centre"] = pos[k]
                    slots[f"obstacle.{name}.velocity"] = vel[k]
                    slots[f"obstacle.{name}.safe"] = fld.tracks[name].radius + margin
                P[sl[("obs", i, k)]] = fam.layout.pack(slots)
        return P

    def _rollout(self, x: dict, controls: list[np.ndarray], t: float) -> list[dict]:
        out = [x]
        for k, u in enumerate(controls):
            out.append(self.step(out[-1], np.asarray(u, float), t + k * self.dt))
        return out

    def _initial_guess(self, x0: dict, t: float, ref_controls: list[np.ndarray]):
        """X̄ (the linearisation points), w0, lam_g0, lam_x0: the shifted previous solution, or
        a rollout of the feed-forward controls."""
        N, m = self.N, self.m
        prev, shift = self._previous, None
        if prev is not None and self.problem.solver.warm_start == "shift":
            s = round((t - prev["t"]) / self.dt)
            if 0 <= s < N:
                shift = s
        if shift is None:
            us = [np.asarray(u, float) for u in ref_controls]
            xbar = self._rollout(x0, us, t)
            w0 = np.concatenate([np.concatenate(us), np.zeros(self.n_delta + self.ns)])
            return xbar, w0, np.zeros(self.n_g), np.zeros(self.n_w)
        src = np.minimum(np.arange(N) + shift, N - 1)
        U = prev["u"][src]
        xbar = [x0] + [prev["states"][k + shift] for k in range(1, N + 1 - shift)]
        # the shifted-in tail: hold the last control, roll the model on
        for k in range(N - shift, N):
            xbar.append(self.step(xbar[k], U[k], t + k * self.dt))
        slacks = self._slack_shift.apply(prev["slacks"], shift)
        w0 = np.concatenate([U.ravel(), np.zeros(self.n_delta), slacks])
        lam_g = self._g_shift.apply(prev["lam_g"], shift)
        lx = prev["lam_x"]
        lam_x = np.concatenate(
            [
                lx[: self.n_u].reshape(N, m)[src].ravel(),
                np.zeros(self.n_delta),
                self._slack_shift.apply(lx[self.n_u + self.n_delta :], shift),
            ]
        )
        return xbar, w0, lam_g, lam_x

    def _failed(self, status: str, message: str, start: float) -> BaselineResult:
        return BaselineResult(
            controls=np.zeros((0, self.m)),
            states=[],
            status=status,
            iterations=0,
            solve_ms=(time.perf_counter() - start) * 1000.0,
            message=message,
            control_names=self.control_names,
        )


class _Shift:
    """Moves per-row values s steps earlier: row (what, k) takes old row (what, k + s), or 0."""

    def __init__(self, keys: list[tuple[object, int]]):
        self.keys = keys
        self.index = {key: i for i, key in enumerate(keys)}
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def apply(self, old: np.ndarray, s: int) -> np.ndarray:
        if s not in self._cache:
            src = np.array([self.index.get((what, k + s), -1) for what, k in self.keys], dtype=int)
            self._cache[s] = (src, src >= 0)
        src, ok = self._cache[s]
        out = np.zeros(len(self.keys))
        out[ok] = old[src[ok]]
        return out
