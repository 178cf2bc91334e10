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

    def run(
        self, initial: gtsam.Values, start: float, columns: tuple | None = None
    ) -> tuple[gtsam.Values, str, int, str]:
        """(values, status, iterations, message) from `initial`; `start` is the tick's start.
        `columns`, the kernel columns and controls `initial` was built from, spare reading them
        back out of it."""
        self.timings = dict.fromkeys(PHASES, 0.0)
        self._initial_columns = columns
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

    def _optimise(self, initial: gtsam.Values, start: float) -> tuple[gtsam.Values, str, int, str]:
        cfg = self.cfg
        if cfg.type == "levenberg_marquardt":
            return self._levenberg_marquardt(initial, start)
        realtime = cfg.mode == "realtime"
        budget = cfg.iterations if realtime else cfg.max_iterations
        deadline = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None
        values = initial
        error, linear = self._evaluate(values, linearize=True)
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
