"""Gauss-Newton with backtracking (our loop over the batched factor evaluation) and gtsam's
Levenberg-Marquardt, in realtime (fixed iterations) or converge (tolerances) mode, with a
deadline after which the best iterate so far is returned."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np

from schemas.problem import Solver as SolverSettings
from service.graph import CompiledProblem

LINE_SEARCH_STEPS = 4


class Optimizer:
    """Runs one compiled graph's optimisation; `holds` is the Values the batch rows were last
    evaluated at, so a report at those values need not evaluate them again."""

    def __init__(self, compiled: CompiledProblem, cfg: SolverSettings):
        self.compiled = compiled
        self.cfg = cfg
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

    def run(self, initial: gtsam.Values, start: float) -> tuple[gtsam.Values, str, int, str]:
        """(values, status, iterations, message) from `initial`; `start` is the tick's start."""
        return self._optimise(initial, start)

    def _evaluate(self, values: gtsam.Values, linearize: bool):
        """Cost at `values` and, if asked, the linearised graph there, from one kernel call."""
        compiled = self.compiled
        graph = compiled.graph
        try:
            compiled.prepare(values)
            self.holds = values
            error = compiled.cost(values)
            linear = graph.linearize(values) if linearize and math.isfinite(error) else None
        finally:
            compiled.batch.armed = False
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
        while iterations < budget:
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
            more = iterations < budget
            # backtracking: a hinge that switches on inside the full Gauss-Newton step can
            # make it worse than where it started; halve the step until the cost decreases
            for _ in range(LINE_SEARCH_STEPS):
                trial = values.retract(delta)
                error, linear = self._evaluate(trial, linearize=more)
                if math.isfinite(error) and error <= previous:
                    break
                delta.scaleInPlace(0.5)
            values = trial
            if not math.isfinite(error):
                return best_values, "diverged", iterations, "cost became non-finite"
            if error <= best_error:
                best_values, best_error = values, error
            if not realtime and self._converged(previous, error):
                status = "converged"
                break
        return best_values, status, iterations, ""

    def _solve_linear(self, linear: gtsam.GaussianFactorGraph, values: gtsam.Values):
        try:
            return linear.optimize(self._ordering)
        except RuntimeError:
            # a nearly singular system (e.g. a state far outside what the weights expect):
            # take one damped step, as Levenberg-Marquardt would, instead of giving up
            damped = linear.clone()
            for key, dim in self._dims.items():
                damped.add(
                    gtsam.JacobianFactor(key, 1e-3 * np.eye(dim), np.zeros(dim), self._unit[dim])
                )
            return damped.optimize(self._ordering)

    def _converged(self, previous: float, error: float) -> bool:
        cfg = self.cfg
        decrease = previous - error
        return abs(decrease) <= cfg.absolute_tolerance or (
            previous > 0 and abs(decrease) / previous <= cfg.relative_tolerance
        )

    def _levenberg_marquardt(self, initial: gtsam.Values, start: float):
        # gtsam's LM keeps its damping between iterations and evaluates factors itself, so the
        # callbacks take their direct (unbatched) path here
        cfg = self.cfg
        realtime = cfg.mode == "realtime"
        budget = cfg.iterations if realtime else cfg.max_iterations
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(budget)
        params.setOrdering(self._ordering)
        lm = gtsam.LevenbergMarquardtOptimizer(self.compiled.graph, initial, params)
        error = lm.error()
        if not math.isfinite(error):
            return initial, "diverged", 0, "cost is not finite at the initial guess"
        deadline = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None
        values, status, iterations = initial, ("ok" if realtime else "max_iterations"), 0
        while iterations < budget:
            if deadline is not None and time.perf_counter() - start > deadline:
                status = "deadline"
                break
            try:
                lm.iterate()
            except RuntimeError as e:
                return values, "diverged", iterations, f"linear solve failed: {e}"
            iterations += 1
            previous, error = error, lm.error()
            if not math.isfinite(error):
                return values, "diverged", iterations, "cost became non-finite"
            # values() is a view into the optimizer, which dies with this call
            values = gtsam.Values(lm.values())
            if not realtime and self._converged(previous, error):
                status = "converged"
                break
        return values, status, iterations, ""
