"""Gauss-Newton with backtracking and Levenberg-Marquardt, both over the compiled kernel (one
native call per cost evaluation, gtsam's elimination for each step), in realtime (fixed
iterations) or converge (tolerances) mode, with a deadline after which the best iterate so far
is returned."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np

from schemas.problem import Solver as SolverSettings
from service.augmented_lagrangian import Multipliers
from service.graph import CompiledProblem

LINE_SEARCH_STEPS = 4
PHASES = ("kernel", "linearize", "elimination")  # where a tick's optimisation time goes
LAMBDA_EXPONENTS = (-8, 8)  # Levenberg-Marquardt damping 10^e, e an integer in this range


class Optimizer:
    """Runs one compiled graph's optimisation; `holds` is the Values the batch rows were last
    evaluated at, so a report at those values need not evaluate them again."""

    def __init__(
        self,
        compiled: CompiledProblem,
        cfg: SolverSettings,
        multipliers: Multipliers | None = None,
    ):
        self.compiled = compiled
        self.cfg = cfg
        # hard factors: their multipliers and penalties are updated after an accepted step that
        # another iteration follows (converge mode: every one; realtime: the extra iterations
        # only), and the kernel re-evaluated so the linearisation sees them; the update after a
        # tick's last iteration is the report's, for the next tick
        self.multipliers = multipliers if multipliers else None
        problem = compiled.problem
        self.holds: gtsam.Values | None = None
        # the graph's structure never changes, so one fill-reducing ordering serves every solve
        self._ordering = compiled.graph.orderingCOLAMD()
        self._dims = {}
        for keys in compiled.state_keys:
            for c, k in keys.items():
                self._dims[k] = compiled.manifolds[c].dim
        for k in compiled.control_keys:
            self._dims[k] = problem.control_dim
        self._unit = {d: gtsam.noiseModel.Unit.Create(d) for d in set(self._dims.values())}
        self.timings = dict.fromkeys(PHASES, 0.0)  # seconds in the last run, per phase
        self._initial_columns: tuple | None = None
        self._lambda = -5  # exponent: 1e-5 is gtsam's initial damping
        self._damping: dict[int, gtsam.GaussianFactorGraph] = {}
        self.prepared: Prepared | None = None  # real-time iteration: see prepare()
        self._prior: PriorRows | None = None

    # ---------------------------------------------- real-time iteration, as acados' RTI
    def prepare(self, initial: gtsam.Values, columns: tuple) -> bool:
        """The preparation phase, before the state arrives: evaluate and linearise every factor
        at `initial` (the shifted warm start, x_0 at its prediction) with the x_0 prior's rows
        left out, and eliminate every variable but x_0's, so that the feedback phase (a new
        x_0 target) costs one small elimination and a back-substitution. False where it does not
        apply (Levenberg-Marquardt; an x_0 prior over more than 3 components)."""
        self.prepared = None
        if self.cfg.type != "gauss_newton":
            return False
        if self._prior is None:
            self._prior = PriorRows(self.compiled)
        prior = self._prior
        if len(prior.keys) > 3:  # gtsam's Python JacobianFactor takes at most three keys
            return False
        self._initial_columns = columns
        error = self._cost(initial)
        if not math.isfinite(error):  # the plain solve reports it (diverged)
            return False
        prior_error = 0.5 * float(np.sum(np.square(self.compiled.program.residual[prior.rows, 0])))
        prior.zero()  # the linearisation without the prior; feedback adds it at the new target
        linear = self._linearize(initial)
        try:
            bayes, rest = linear.eliminatePartialSequential(prior.head)
        except RuntimeError:  # nearly singular: the plain solve's damped fallback handles it
            self.holds = None  # the kernel's rows lack the prior: not a point to report from
            return False
        self.prepared = Prepared(initial, error - prior_error, bayes, rest)
        return True

    def _feedback(self) -> tuple[float, gtsam.VectorValues]:
        """The prepared point's cost and first Gauss-Newton step under the x_0 target now in the
        kernel's parameters (the prior's rows from its single-step kernel at the prepared x_0)."""
        prep, prior = self.prepared, self._prior
        assert prep is not None and prior is not None
        self.prepared = None
        t = time.perf_counter()
        factor, error = prior.factor()
        self.timings["kernel"] += time.perf_counter() - t
        t = time.perf_counter()
        root = gtsam.GaussianFactorGraph()
        root.push_back(prep.rest)
        root.add(factor)
        delta = prep.bayes.optimize(root.eliminateSequential(prior.tail).optimize())
        self.timings["elimination"] += time.perf_counter() - t
        return prep.error + error, delta

    def run(
        self, initial: gtsam.Values | None, start: float, columns: tuple | None = None
    ) -> tuple[gtsam.Values, str, int, str]:
        """(values, status, iterations, message) from `initial`; `start` is the tick's start.
        `columns`, the kernel columns and controls `initial` was built from, spare reading them
        back out of it. `initial` None: from the prepared point (prepare(), Gauss-Newton)."""
        self.timings = dict.fromkeys(PHASES, 0.0)
        self._initial_columns = columns
        if initial is None:
            assert self.prepared is not None and self.cfg.type == "gauss_newton"
            initial = self.prepared.values
            return self._optimise(initial, start, first=self._feedback())
        self.prepared = None
        return self._optimise(initial, start)

    def _cost(self, values: gtsam.Values) -> float:
        """Cost at `values` from one kernel call; the kernel's buffers then hold `values`."""
        t = time.perf_counter()
        if self._initial_columns is not None:  # the columns `values` was built from
            self.compiled.prepare_columns(*self._initial_columns)
            self._initial_columns = None
        else:
            self.compiled.prepare(values)
        self.compiled.batch.armed = False
        self.holds = values
        cost = self.compiled.cost(values)
        self.timings["kernel"] += time.perf_counter() - t
        return cost

    def _cost_step(self, values: gtsam.Values, base, delta) -> tuple[gtsam.Values, float]:
        """values ⊞ delta and its cost, the kernel's columns retracted from `base` in numpy."""
        t = time.perf_counter()
        trial = values.retract(delta)
        self.compiled.prepare_step(base, delta)
        self.compiled.batch.armed = False
        self.holds = trial
        cost = self.compiled.cost(trial)
        self.timings["kernel"] += time.perf_counter() - t
        return trial, cost

    def _refresh(self, values: gtsam.Values) -> float:
        """Cost at `values`, whose columns the kernel holds, after its parameters changed."""
        t = time.perf_counter()
        self.compiled.program.evaluate()
        self.holds = values
        cost = self.compiled.cost(values)
        self.timings["kernel"] += time.perf_counter() - t
        return cost

    def _constraints_met(self) -> bool:
        """Hard factors within tolerance at the kernel's point (always, without any)."""
        al = self.multipliers
        return al is None or al.measure(self.compiled.program.residual) <= al.tolerance

    def _update_multipliers(self, values: gtsam.Values) -> float:
        """λ and ρ updated at `values` (the kernel's point); the cost there under the new ones."""
        assert self.multipliers is not None and self.holds is values
        self.multipliers.update(self.compiled.program.residual)
        return self._refresh(values)

    def _linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """The linearised graph at `values`, which the last `_cost` call must have been at."""
        assert self.holds is values
        t = time.perf_counter()
        self.compiled.batch.armed = True
        try:
            return self.compiled.graph.linearize(values)
        finally:
            self.compiled.batch.armed = False
            self.timings["linearize"] += time.perf_counter() - t

    def _evaluate(self, values: gtsam.Values, linearize: bool):
        error = self._cost(values)
        linear = self._linearize(values) if linearize and math.isfinite(error) else None
        return error, linear

    def _optimise(
        self, initial: gtsam.Values, start: float, first: tuple | None = None
    ) -> tuple[gtsam.Values, str, int, str]:
        """`first`: (cost, step) of the first iteration, already made (the feedback phase)."""
        cfg = self.cfg
        if cfg.type == "levenberg_marquardt":
            return self._levenberg_marquardt(initial, start)
        realtime = cfg.mode == "realtime"
        budget = cfg.iterations if realtime else cfg.max_iterations
        deadline = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None
        values = initial
        if first is None:
            error, linear = self._evaluate(values, linearize=True)
        else:
            (error, step), linear = first, None
        if not math.isfinite(error):
            return initial, "diverged", 0, "cost is not finite at the initial guess"
        best_values, best_error = values, error
        status = "ok" if realtime else "max_iterations"
        iterations = 0
        # realtime mode: up to constraint_iterations more while a hard factor is beyond its
        # tolerance (a tick far from every constraint costs what soft mode's does)
        extra = cfg.constraint_iterations if self.multipliers is not None and realtime else 0
        while iterations < budget + extra:
            if deadline is not None and time.perf_counter() - start > deadline:
                status = "deadline"
                break
            try:
                if first is not None:
                    delta, first = step, None
                else:
                    delta = self._solve_linear(linear, values)
            except RuntimeError as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else "indeterminate"
                return best_values, "diverged", iterations, f"linear solve failed: {first}"
            iterations += 1
            previous = error
            # backtracking: a hinge that switches on inside the full Gauss-Newton step can
            # make it worse than where it started; halve the step until the cost decreases
            base = self.compiled.snapshot()
            for _ in range(LINE_SEARCH_STEPS):
                trial, error = self._cost_step(values, base, delta)
                if math.isfinite(error) and error <= previous:
                    break
                delta.scaleInPlace(0.5)
            values = trial
            if not math.isfinite(error):
                return best_values, "diverged", iterations, "cost became non-finite"
            if error <= best_error:
                best_values, best_error = values, error
            if not realtime and self._converged(previous, error) and self._constraints_met():
                status = "converged"
                break
            more = iterations < budget
            if not more and iterations < budget + extra:
                more = not self._constraints_met()
            if not more:
                break
            # hard factors: realtime mode's base iterations keep the tick's multipliers (their
            # update is the report's) and each extra one updates them; converge mode every one
            update = not realtime or iterations >= budget
            if self.multipliers is not None and error <= previous and update:
                # the Lagrangian changes: the best so far is judged under the new one
                error = self._update_multipliers(values)
                best_values, best_error = values, error
            linear = self._linearize(values)  # only the accepted step is linearised
        return best_values, status, iterations, ""

    def _solve_linear(self, linear: gtsam.GaussianFactorGraph, values: gtsam.Values):
        t = time.perf_counter()
        try:
            return self._eliminate(linear)
        except RuntimeError:
            # a nearly singular system (e.g. a state far outside what the weights expect):
            # take one damped step, as Levenberg-Marquardt would, instead of giving up
            damped = linear.clone()
            for key, dim in self._dims.items():
                damped.add(
                    gtsam.JacobianFactor(key, 1e-3 * np.eye(dim), np.zeros(dim), self._unit[dim])
                )
            return self._eliminate(damped)
        finally:
            self.timings["elimination"] += time.perf_counter() - t

    def _eliminate(self, linear: gtsam.GaussianFactorGraph) -> gtsam.VectorValues:
        # sequential elimination along the fixed COLAMD ordering: ~7 % faster here than the
        # multifrontal default (a chain has nothing for the Bayes tree's cliques to gain)
        return linear.eliminateSequential(self._ordering).optimize()

    def _converged(self, previous: float, error: float) -> bool:
        cfg = self.cfg
        decrease = previous - error
        return abs(decrease) <= cfg.absolute_tolerance or (
            previous > 0 and abs(decrease) / previous <= cfg.relative_tolerance
        )

    def _levenberg_marquardt(self, initial: gtsam.Values, start: float):
        """Levenberg-Marquardt on the same kernel as Gauss-Newton: a rejected step costs one
        kernel call and raises the damping; the damping carries over from tick to tick."""
        cfg = self.cfg
        realtime = cfg.mode == "realtime"
        budget = cfg.iterations if realtime else cfg.max_iterations
        deadline = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None
        values = initial
        error, linear = self._evaluate(values, linearize=True)
        if not math.isfinite(error):
            return initial, "diverged", 0, "cost is not finite at the initial guess"
        status, iterations = ("ok" if realtime else "max_iterations"), 0
        lam, (lo, hi) = self._lambda, LAMBDA_EXPONENTS
        extra = cfg.constraint_iterations if self.multipliers is not None and realtime else 0
        limit = budget  # raised one at a time, up to budget + extra, while a hard row is violated
        while iterations < limit:
            if deadline is not None and time.perf_counter() - start > deadline:
                status = "deadline"
                break
            iterations += 1
            t = time.perf_counter()
            try:
                delta = self._eliminate(self._damped(linear, lam))
            except RuntimeError:
                lam = min(lam + 1, hi)
                continue
            finally:
                self.timings["elimination"] += time.perf_counter() - t
            if self.holds is not values:  # a rejected trial overwrote the kernel's columns
                self._cost(values)
            trial, trial_error = self._cost_step(values, self.compiled.snapshot(), delta)
            if not (math.isfinite(trial_error) and trial_error <= error):
                if lam >= hi:
                    break
                lam += 1
                continue
            previous, error, values = error, trial_error, trial
            lam = max(lam - 1, lo)
            if not realtime and self._converged(previous, error) and self._constraints_met():
                status = "converged"
                break
            more = iterations < budget
            if not more and iterations < budget + extra and not self._constraints_met():
                more, limit = True, iterations + 1
            if more:
                if self.multipliers is not None and (not realtime or iterations >= budget):
                    error = self._update_multipliers(values)
                linear = self._linearize(values)
        self._lambda = lam
        return values, status, iterations, ""

    def _damped(self, linear: gtsam.GaussianFactorGraph, exponent: int):
        """linear + 10^exponent ‖δ‖²: one prior per variable, built once per damping value."""
        prior = self._damping.get(exponent)
        if prior is None:
            prior = gtsam.GaussianFactorGraph()
            root = math.sqrt(10.0**exponent)
            for key, dim in self._dims.items():
                prior.add(key, root * np.eye(dim), np.zeros(dim), self._unit[dim])
            self._damping[exponent] = prior
        damped = linear.clone()
        damped.push_back(prior)
        return damped


class Prepared:
    """A prepared iteration: its point, its cost without the x_0 prior, and the elimination of
    every variable but x_0's (a Bayes net given x_0, and the factor left on x_0)."""

    def __init__(self, values, error: float, bayes, rest) -> None:
        self.values, self.error, self.bayes, self.rest = values, error, bayes, rest


class PriorRows:
    """The x_0 prior (the `initial` family) in the kernel's stage arrays, and the orderings that
    eliminate x_0 last."""

    def __init__(self, compiled: CompiledProblem) -> None:
        prog = compiled.program
        self.prog = prog
        self.index = next(i for i, f in enumerate(prog.families) if f.kind == "initial")
        fam = prog.families[self.index]
        self.family = fam
        self.rows = slice(prog.offsets[self.index], prog.offsets[self.index] + fam.rows)
        comps = list(compiled.problem.state)
        self.at = [comps.index(v.component) for v in fam.variables]
        self.keys = [compiled.state_keys[0][v.component] for v in fam.variables]
        self.blocks = [(v, prog._dim(v)) for v in prog.stage_vars if v.offset == 0]
        order = gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(
            compiled.graph, list(compiled.state_keys[0].values())
        )
        keys = [order.at(i) for i in range(order.size())]
        n = len(compiled.state_keys[0])
        self.head, self.tail = gtsam.Ordering(), gtsam.Ordering()
        for k in keys[:-n]:
            self.head.push_back(k)
        for k in keys[-n:]:
            self.tail.push_back(k)
        self.unit = gtsam.noiseModel.Unit.Create(fam.rows)

    def zero(self) -> None:
        """Take the prior's rows at step 0 out of the kernel's arrays (before a linearize)."""
        prog = self.prog
        prog.residual[self.rows, 0] = 0.0
        for v, d in self.blocks:
            prog.jacobian[v][self.rows, 0:d] = 0.0

    def factor(self) -> tuple[gtsam.JacobianFactor, float]:
        """The prior at the kernel's x_0 columns and its target now in the parameters: one
        JacobianFactor and its cost, from the family's single-step kernel."""
        prog, fam = self.prog, self.family
        cols = [prog.columns[j][:, 0] for j in self.at]
        r, J = prog.single(self.index, cols, prog.params[self.index][:, 0])
        W = fam.whiten
        b = -(W @ r)
        args: list = []
        for key, block in zip(self.keys, J, strict=True):
            args += [key, W @ block]
        return gtsam.JacobianFactor(*args, b, self.unit), 0.5 * float(b @ b)
