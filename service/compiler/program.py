"""One problem compiled: its families, and one native kernel that evaluates every family at
every step in a single call per Gauss–Newton iteration.

The kernel reads each state component's columns for steps 0..N, the controls for 0..N-1 and
every family's per-step parameters, and writes every family's residual rows and Jacobian blocks
into preallocated arrays; the gtsam callbacks only hand those out. The same library exports
the stage function it maps (one step on its own: callers outside the solver's own loop, the
prepared tick's prior), the retraction and measure kernels of a trial step, and the model's
continuous dynamics and discrete step (warm starts, the bench plant).
"""

from __future__ import annotations

import time

import casadi as ca
import gtsam
import numpy as np

from schemas.problem import Problem
from service.compiler import chain, flatness, kernels
from service.compiler.families import Builder, Family, Var
from service.compiler.model import SymbolicModel


class Program:
    """`fast_start`: kernels built at -O0 and optimised in the background unless cached
    (kernels.build; `library.wait()` waits for the optimised code). GRAPHMPC_KERNEL_OPT, if
    set, fixes the level instead."""

    def __init__(self, problem: Problem, backend: str = "auto", fast_start: bool = True):
        start = time.perf_counter()
        self.problem = problem
        self.N = problem.horizon.steps
        self.model = model = SymbolicModel(problem)
        # ordered by step range so that the families acting at a step are adjacent rows of
        # the stage layout: x_0 only, 0..N-1, 1..N-1, 1..N, N only
        self.families = sorted(
            self._families(Builder(problem, model)), key=lambda f: (f.steps.start, f.steps.stop)
        )
        # One fixed prefix: the cache key is the generated C, so a problem that only differs
        # in what compiles to nothing (description, solver.iterations) reuses its kernel. The
        # names never clash: each library is its own dlopen (RTLD_LOCAL, no soname) whose
        # exported wrappers call static code, and ctypes looks names up per handle.
        self._prefix = "gm"
        rate = problem.factor("control_rate")
        self.rate_sigma: np.ndarray | None = None  # the control rate's sigma per control
        if rate is not None:
            self.rate_sigma = np.broadcast_to(np.asarray(rate.sigma, float), (self.model.m,))
        functions = [self._all(), self._stage, self._continuous(), self._discrete()]
        functions += [self._retract(), self._measure(), self._prior()]
        # the Riccati recursion of the `chain` linear solver, where the horizon is one
        self.chain_reason = chain.applies(self)
        if problem.solver.linear_solver == "chain" and self.chain_reason is not None:
            raise ValueError(f"solver.linear_solver: chain does not apply: {self.chain_reason}")
        if problem.solver.linear_solver == "gtsam" and self.chain_reason is None:
            self.chain_reason = "solver.linear_solver is gtsam"
        if self.chain_reason is None:
            functions += chain.ChainBuilder(self, self._prefix).functions()
        flat = flatness.flat(problem)
        if flat:  # the reference window's attitudes and feed-forward
            functions += flatness.window_functions(self.N + 1, problem.preset, self._prefix)
        self.library = kernels.build(
            functions,
            backend=backend,  # type: ignore[arg-type]
            fast_start=fast_start,
            together=[(f"{self._prefix}_all", f"{self._prefix}_stage")],  # all maps stage
        )
        self.chain: tuple[kernels.Kernel, kernels.Kernel] | None = None
        if self.chain_reason is None:
            lib = self.library
            self.chain = (lib[f"{self._prefix}_chain_back"], lib[f"{self._prefix}_chain_fwd"])
        self.kernel = self.library[f"{self._prefix}_all"]
        # (attitudes, feed-forward) of a solve's reference window, None where the preset takes
        # no reference from flatness (ReferenceTrajectory's `flat`)
        self.flat: tuple[kernels.Kernel, kernels.Kernel] | None = None
        if flat:
            lib = self.library
            self.flat = (
                lib[f"{self._prefix}_flat_attitude"],
                lib[f"{self._prefix}_flat_feedforward"],
            )
        self.f_kernel = self.library[f"{self._prefix}_f"]
        self.step_kernel = self.library[f"{self._prefix}_step"]
        self.stage_kernel = self.library[f"{self._prefix}_stage"]  # one step, on its own
        self.compile_seconds = time.perf_counter() - start
        comps = list(problem.state)
        self.columns = self.kernel.inputs[: len(comps)]  # per component: data x (N+1)
        self.controls = self.kernel.inputs[len(comps)]  # m x N
        # the kernel's (N+1)-wide parameter inputs, one per family that has parameters, and per
        # family its parameters at its own steps (a view into its input; None: it has none)
        self._param_inputs = self.kernel.inputs[len(comps) + 1 : -1]
        # the whitening diagonals (sigmas are runtime data: a weight change compiles nothing),
        # shared by the stage and prior kernels
        self.weights = self.kernel.inputs[-1]
        self.weights[:, 0] = self.weight_values()
        self.stage_kernel.bind(inputs={len(self.stage_kernel.inputs) - 1: self.weights})
        inputs = iter(self._param_inputs)
        self.params: list[np.ndarray | None] = [
            next(inputs)[:, f.steps.start : f.steps.stop] if f.params else None
            for f in self.families
        ]
        for f, buf in zip(self.families, self.params, strict=True):
            for name, value in f.constants.items():  # the problem's own: every step alike
                buf[f.layout[name]] = np.asarray(value, dtype=float)[:, None]
        # the stage arrays: whitened residual rows per step, one Jacobian array per variable
        self.residual = self.kernel.outputs[0]
        self.jacobian = dict(zip(self.stage_vars, self.kernel.outputs[1:], strict=True))
        # a step is retracted into the kernel's own input columns, and measured from its rows
        self.retract_kernel = self.library[f"{self._prefix}_retract"]
        n = len(comps) + 1
        self.retract_kernel.bind(outputs=dict(enumerate(self.kernel.inputs[:n])))
        self.measure_kernel = self.library[f"{self._prefix}_measure"]
        # 1 / the control rate's sigma, the measure's and the recursion's (runtime data too)
        self.rate_weights = self.measure_kernel.inputs[2]
        if self.rate_sigma is not None:
            self.rate_weights[:, 0] = 1.0 / self.rate_sigma
        self.measure_kernel.bind(inputs={0: self.residual, 1: self.controls})
        if self.chain is not None:  # the recursion's step is the retraction's tangent
            fwd = self.chain[1]
            self.retract_kernel.bind(inputs={n: fwd.outputs[0], n + 1: fwd.outputs[1]})
        # the x_0 prior alone, reading x_0's columns and its target where the kernel has them
        self.prior_kernel = self.library[f"{self._prefix}_prior"]
        x0 = {j: col[:, 0:1] for j, col in enumerate(self.columns)}
        # the prior acts at step 0 alone: its parameters' view is that step's column
        self.prior_kernel.bind(
            inputs={**x0, len(comps): self.params[self.initial], len(comps) + 1: self.weights}
        )
        self._views: dict[int, tuple[np.ndarray, list[np.ndarray]]] = {}
        self._components = comps
        self._mans = [model.manifolds[c] for c in comps]
        # the numeric Lie paths of its groups (warm starts, the tick's Values, the reference
        # window's attitudes), built now rather than inside the first real-time tick
        for man in self._mans:
            man.warm()

    def stage_blocks(self, k: int) -> tuple[np.ndarray, list[np.ndarray]]:
        """Step k's whitened rows and Jacobian blocks (its `step_vars`): views into the
        kernel's arrays, made once (the arrays are filled in place, never replaced)."""
        views = self._views.get(k)
        if views is None:
            rows = self.step_rows[k]
            blocks = []
            for v in self.step_vars[k]:
                d = self._dim(v)
                blocks.append(self.jacobian[v][rows, k * d : (k + 1) * d])
            views = self._views[k] = (self.residual[rows, k], blocks)
        return views

    def stage_at(self, k: int, column) -> tuple[np.ndarray, list[np.ndarray]]:
        """Step k evaluated on its own by the stage function the kernel maps over the horizon
        (the same code, so the same rows): `column(var)` gives a variable of the step's
        kernel column. For callers outside the solver's armed loop."""
        rows, blocks = self.step_at(k, {v: column(v) for v in self.step_vars[k]})
        at = self.step_rows[k]
        return rows[at], [blocks[v][at] for v in self.step_vars[k]]

    def step_at(
        self, k: int, columns: dict[Var, np.ndarray]
    ) -> tuple[np.ndarray, dict[Var, np.ndarray]]:
        """Every family acting at step k at these columns of the step's variables (one left out
        reads zeros: no family acting there reads it), with step k's parameters: the whitened
        stage rows and the Jacobian block of every stage variable (views into the stage
        kernel's outputs, valid until its next call)."""
        kern = self.stage_kernel
        ins = iter(kern.inputs)
        for offset in (0, 1):
            for c in self._components:
                buf = next(ins)
                col = columns.get(Var(c, offset))
                buf[:, 0] = 0.0 if col is None else col
        buf = next(ins)
        u = columns.get(Var(None))
        buf[:, 0] = 0.0 if u is None else u
        for full in self._param_inputs:  # step k's parameters, family by family
            next(ins)[:, 0] = full[:, k]
        mask = next(ins)
        for i, f in enumerate(self.families):
            mask[i, 0] = 1.0 if k in f.steps else 0.0
        kern()
        return kern.outputs[0][:, 0], dict(zip(self.stage_vars, kern.outputs[1:], strict=True))

    # ---------------------------------------------------------------- building
    def _families(self, b: Builder) -> list[Family]:
        return b.priors() + b.from_factors()

    def _stage_layout(self) -> None:
        """Every family's rows stacked into one per-step block ("stage"): one factor per step
        holds them all, so gtsam calls one Python callback per step, not one per family."""
        self.offsets, rows = [], 0
        for f in self.families:
            self.offsets.append(rows)
            rows += f.rows
        self.stage_rows = rows
        comps = list(self.problem.state)
        order = [Var(c, 0) for c in comps] + [Var(None)] + [Var(c, 1) for c in comps]
        used = {v for f in self.families for v in f.variables}
        self.stage_vars = [v for v in order if v in used]
        # per step: the variables some family active there reads, and the rows it has (a
        # family's rows are zero at steps it does not act on: they are left out of the factor)
        self.step_vars: list[list[Var]] = []
        self.step_rows: list[slice] = []
        for k in range(self.N + 1):
            active = [i for i, f in enumerate(self.families) if k in f.steps]
            used_k = {v for i in active for v in self.families[i].variables}
            self.step_vars.append([v for v in self.stage_vars if v in used_k])
            lo = min((self.offsets[i] for i in active), default=0)
            hi = max((self.offsets[i] + self.families[i].rows for i in active), default=0)
            self.step_rows.append(slice(lo, hi))  # zero rows between active families stay

    def _dim(self, v: Var) -> int:
        return self.model.m if v.component is None else self.model.manifolds[v.component].dim

    def _stage_function(self) -> ca.Function:
        """Every family at one step, whitened, in the stage layout; `mask` switches off (to
        exact zeros, whatever the inputs) the families that do not act at the step."""
        model, fams = self.model, self.families
        cols = {0: model.columns("x0_"), 1: model.columns("x1_")}
        u = ca.SX.sym("u", model.m)
        params = [ca.SX.sym(f"p{i}", f.params) for i, f in enumerate(fams)]
        mask = ca.SX.sym("mask", len(fams))
        weights = ca.SX.sym("w", self.stage_rows)
        R, J = [], {v: [] for v in self.stage_vars}
        for i, f in enumerate(fams):
            args = [u if v.component is None else cols[v.offset][v.component] for v in f.variables]
            out = f.fn(*args, params[i])
            W = self._whitening(i, weights)
            on = mask[i] > 0

            def masked(x: ca.SX, on: ca.SX = on) -> ca.SX:
                return ca.if_else(on, x, ca.SX.zeros(x.shape))

            R.append(masked(ca.mtimes(W, out[0])))
            for v in self.stage_vars:
                if v in f.variables:
                    J[v].append(masked(ca.mtimes(W, out[1 + f.variables.index(v)])))
                else:
                    J[v].append(ca.SX.zeros(f.rows, self._dim(v)))
        ins = [*cols[0].values(), *cols[1].values(), u]
        ins += [p for p, f in zip(params, fams, strict=True) if f.params] + [mask, weights]
        outs = [ca.vertcat(*R)] + [ca.vertcat(*J[v]) for v in self.stage_vars]
        return ca.Function(f"{self._prefix}_stage", ins, outs)

    def _whitening(self, i: int, weights: ca.SX) -> ca.SX | ca.DM:
        """Family i's whitening: its diagonal read from the stage's `weights` input (its rows
        of it), so that a problem differing only in sigmas is the same C and the same kernel;
        a full (non-diagonal) whitening stays a constant."""
        f = self.families[i]
        if self._diagonal(f):
            lo = self.offsets[i]
            return ca.diag(weights[lo : lo + f.rows])
        return ca.DM(f.whiten)

    @staticmethod
    def _diagonal(f: Family) -> bool:
        w = np.asarray(f.whiten, dtype=float)
        return bool(np.count_nonzero(w - np.diag(np.diag(w))) == 0)

    def weight_values(self) -> np.ndarray:
        """The stage rows' whitening diagonals (1 where a family's whitening is a constant):
        what the kernels' weights input holds."""
        out = np.ones(self.stage_rows)
        for i, f in enumerate(self.families):
            if self._diagonal(f):
                out[self.offsets[i] : self.offsets[i] + f.rows] = np.diag(f.whiten)
        return out

    def _all(self) -> ca.Function:
        """All families at all steps in the stage layout: R (rows x N+1) and per stage variable
        J (rows x dim (N+1)), one stage function mapped over the steps (no concatenation: the
        map writes each step's block in place); a family's rows are zero where it does not act."""
        self._stage_layout()
        N, model = self.N, self.model
        stage = self._stage = self._stage_function()
        X = {c: ca.MX.sym(c, m.data, N + 1) for c, m in model.manifolds.items()}
        U = ca.MX.sym("u", model.m, N)
        P = [ca.MX.sym(f"p{i}", f.params, N + 1) for i, f in enumerate(self.families) if f.params]
        mask = np.zeros((len(self.families), N + 1))
        for i, f in enumerate(self.families):
            mask[i, f.steps.start : f.steps.stop] = 1.0
        # x_{k+1} and u_k at the last step do not exist: any finite stand-in, masked out
        nxt = [ca.horzcat(x[:, 1:], x[:, N:]) for x in X.values()]
        Up = ca.horzcat(U, ca.MX.zeros(model.m, 1))
        weights = ca.MX.sym("w", self.stage_rows)  # one column, every step's (map broadcasts)
        outs = stage.map(N + 1)(*X.values(), *nxt, Up, *P, ca.DM(mask), weights)
        return ca.Function(f"{self._prefix}_all", [*X.values(), U, *P, weights], outs)

    def _retract(self) -> ca.Function:
        """(columns..., U, DX, DU, alpha) -> (columns..., U) of the point ⊞ alpha (DX, DU): every
        step's every component by its group's own retraction, DX the tangents stacked per step
        (nx x N+1, components in the file's order), DU the controls' (m x N)."""
        N, model = self.N, self.model
        mans = model.manifolds
        cols = model.columns("x")
        dims = [m.dim for m in mans.values()]
        dx = ca.SX.sym("dx", int(sum(dims)))
        alpha = ca.SX.sym("alpha")
        outs, at = [], 0
        for (c, m), d in zip(mans.items(), dims, strict=True):
            outs.append(m.sym_retract_data(cols[c], alpha * dx[at : at + d]))
            at += d
        one = ca.Function("retract_one", [*cols.values(), dx, alpha], outs)
        X = [ca.MX.sym(c, m.data, N + 1) for c, m in mans.items()]
        U = ca.MX.sym("u", model.m, N)
        DX, DU = ca.MX.sym("dx", at, N + 1), ca.MX.sym("du", model.m, N)
        a = ca.MX.sym("alpha")
        moved = one.map(N + 1)(*X, DX, ca.repmat(a, 1, N + 1))
        moved = moved if isinstance(moved, list | tuple) else [moved]
        return ca.Function(f"{self._prefix}_retract", [*X, U, DX, DU, a], [*moved, U + a * DU])

    def _measure(self) -> ca.Function:
        """(R, U) -> (cost, defect): 0.5 Σ‖r‖² over the weighed rows (every whitened row but the
        dynamics', which are held exactly, plus the control rate's from U) and the dynamics
        defect's l1 norm, Σ|r| over its rows at steps 0..N-1."""
        N, m = self.N, self.model.m
        R, U = ca.MX.sym("R", self.stage_rows, N + 1), ca.MX.sym("u", m, N)
        weighed = np.ones(self.stage_rows, dtype=bool)
        defect = ca.MX(0.0)
        for i, f in enumerate(self.families):
            if f.exact:
                rows = slice(self.offsets[i], self.offsets[i] + f.rows)
                weighed[rows] = False
                defect = ca.sum1(ca.sum2(ca.fabs(R[rows, :N])))
        cost = ca.sumsqr(R[np.nonzero(weighed)[0].tolist(), :])
        rate_w = ca.MX.sym("rate_w", m)  # Program.rate_weights
        if self.rate_sigma is not None and N > 1:
            dU = (U[:, 1:] - U[:, :-1]) * ca.repmat(rate_w, 1, N - 1)
            cost += ca.sumsqr(dU)
        return ca.Function(f"{self._prefix}_measure", [R, U, rate_w], [0.5 * cost, defect])

    @property
    def initial(self) -> int:
        """The index of the x_0 prior's family (every program has one)."""
        return next(i for i, f in enumerate(self.families) if f.kind == "initial")

    def _prior(self) -> ca.Function:
        """(x_0's columns per component, the prior's parameters) -> (its whitened rows, their
        Jacobian over the whole x_0 tangent, components in state order): a prepared tick's
        feedback phase evaluates the prior alone at the measured x_0's target."""
        f = self.families[self.initial]
        cols = self.model.columns("x")
        params = ca.SX.sym("p", f.params)
        out = f.fn(*(cols[v.component] for v in f.variables), params)
        weights = ca.SX.sym("w", self.stage_rows)  # the stage's: the prior reads its own rows
        W = self._whitening(self.initial, weights)
        blocks = []
        for c, m in self.model.manifolds.items():
            v = Var(c, 0)
            J = out[1 + f.variables.index(v)] if v in f.variables else ca.SX.zeros(f.rows, m.dim)
            blocks.append(ca.mtimes(W, J))
        return ca.Function(
            f"{self._prefix}_prior",
            [*cols.values(), params, weights],
            [ca.mtimes(W, out[0]), ca.horzcat(*blocks)],
        )

    def _continuous(self) -> ca.Function:
        model = self.model
        cols = model.columns("x")
        u, t = ca.SX.sym("u", model.m), ca.SX.sym("t")
        f = model.f(model.points(cols), u, t)
        return ca.Function(f"{self._prefix}_f", [*cols.values(), u, t], list(f.values()))

    def _discrete(self) -> ca.Function:
        model = self.model
        cols = model.columns("x")
        u, t = ca.SX.sym("u", model.m), ca.SX.sym("t")
        nxt = model.step(model.points(cols), u, t, self.problem.horizon.dt)
        outs = [model.manifolds[c].sym_data(nxt[c]) for c in cols]
        return ca.Function(f"{self._prefix}_step", [*cols.values(), u, t], outs)

    # --------------------------------------------------------------- numerics
    def read(self, values: gtsam.Values, state_keys: list[dict[str, int]], ukeys: list[int]):
        for c, m, buf in zip(self._components, self._mans, self.columns, strict=True):
            m.gtsam.read(values, [k[c] for k in state_keys], buf)
        U = self.controls
        for j, key in enumerate(ukeys):
            U[:, j] = values.atVector(key)

    def evaluate(self) -> None:
        self.kernel()

    def continuous(self, x: dict[str, np.ndarray], u: np.ndarray, t: float) -> dict:
        """Tangent velocity of every component at numeric point x (the plant's right side)."""
        out = self._at_point(self.f_kernel, x, u, t)
        return {c: col.copy() for c, col in zip(self._components, out, strict=True)}

    def step(self, x: dict[str, np.ndarray], u: np.ndarray, t: float) -> dict:
        """x_{k+1} = the model's discrete step (its integrator) from numeric point x."""
        out = self._at_point(self.step_kernel, x, u, t)
        return {
            c: m.from_data(col) for c, m, col in zip(self._components, self._mans, out, strict=True)
        }

    def step_data(self, columns: list[np.ndarray], u: np.ndarray, t: float) -> list[np.ndarray]:
        """`step` on kernel columns (one data vector per component, in state order): the next
        point's columns, views into the step kernel's outputs (valid until its next call)."""
        k = self.step_kernel
        for buf, col in zip(k.inputs, columns, strict=False):
            buf[:, 0] = col
        k.inputs[-2][:, 0] = u
        k.inputs[-1][0, 0] = t
        k()
        return [o[:, 0] for o in k.outputs]

    def roll_data(
        self, columns: list[np.ndarray], controls: np.ndarray, first: int, t: float, dt: float
    ) -> None:
        """`step_data` from step `first` to the horizon's end, in place: each component's column
        k + 1 from column k under controls[:, k] (m x N), the i-th step taken at t + i dt."""
        for i, k in enumerate(range(first, controls.shape[1])):
            nxt = self.step_data([c[:, k] for c in columns], controls[:, k], t + i * dt)
            for col, x in zip(columns, nxt, strict=True):
                col[:, k + 1] = x

    def _at_point(self, k: kernels.Kernel, x: dict, u: np.ndarray, t: float) -> list:
        """One call of a (columns..., u, t) kernel at numeric point x: its outputs' columns."""
        for buf, c, m in zip(k.inputs, self._components, self._mans, strict=False):
            buf[:, 0] = m.to_data(x[c])
        k.inputs[-2][:, 0] = u
        k.inputs[-1][0, 0] = t
        k()
        return [o[:, 0] for o in k.outputs]
