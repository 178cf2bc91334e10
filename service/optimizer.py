"""The optimiser: one loop over the compiled kernel (one native call per cost evaluation, the
generated Riccati recursion or gtsam's elimination for each step) whose iterations a step rule
makes (service/step_rules.py: Gauss-Newton's line search or Levenberg-Marquardt's damping), in
realtime (a fixed budget) or converge (tolerances) mode, with a deadline after which the best
point so far is returned; and the real-time iteration's preparation and feedback phases
(service/realtime_iteration.py holds their pieces)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from schemas.problem import Solver as SolverSettings
from service.augmented_lagrangian import Multipliers
from service.graph import CompiledProblem, HeldStep
from service.merit import Merit
from service.realtime_iteration import RealTimeIteration
from service.riccati import Riccati
from service.step_rules import Damping, LineSearch, Move, solve_failure

PHASES = ("kernel", "linearize", "elimination")  # where a tick's optimisation time goes


@dataclass
class Outcome:
    """One run of the loop: the point it reports, how it ended, the iterations it made, why
    (for a failure) and the point's merit."""

    values: object
    status: str
    iterations: int
    message: str = ""
    error: float = math.nan


class Optimizer:
    """Runs one compiled graph's optimisation. Which point the kernel holds is the compiled
    problem's to say (`holds`, read-only here): a report at that point need not evaluate it
    again."""

    def __init__(
        self,
        compiled: CompiledProblem,
        cfg: SolverSettings,
        multipliers: Multipliers | None = None,
    ):
        self.compiled = compiled
        self.cfg = cfg
        self.realtime = cfg.mode == "realtime"
        # hard factors: their multipliers and penalties are updated after an accepted step that
        # another iteration follows (converge mode: every one; realtime: the extra iterations
        # only), and the kernel re-evaluated so the linearisation sees them; the update after a
        # tick's last iteration is the solver's, for the next tick
        self.multipliers = multipliers if multipliers else None
        problem = compiled.problem
        # the graph's structure never changes, so one fill-reducing ordering serves every solve
        self._ordering = compiled.graph.orderingCOLAMD()
        self.dims: dict[int, int] = {}  # every variable's tangent dimension, by key
        for keys in compiled.state_keys:
            for c, k in keys.items():
                self.dims[k] = compiled.manifolds[c].dim
        for k in compiled.control_keys:
            self.dims[k] = problem.control_dim
        self.unit = {d: gtsam.noiseModel.Unit.Create(d) for d in set(self.dims.values())}
        self.timings = dict.fromkeys(PHASES, 0.0)  # seconds in the last run, per phase
        self._initial_columns: tuple | None = None
        # what the line search compares: the cost and an exact penalty on the dynamics defect
        self.merit = Merit(compiled, cfg.dynamics_tolerance)
        self.rule: LineSearch | Damping = (
            Damping() if cfg.type == "levenberg_marquardt" else LineSearch()
        )
        # the step's linear solver: the generated Riccati recursion where the horizon is a
        # chain with the model held exactly, else gtsam's elimination (the general path)
        self.riccati = None
        if compiled.program.chain is not None:
            self.riccati = Riccati(compiled, retries=isinstance(self.rule, Damping))
        self.rti = RealTimeIteration()  # acados' RTI: prepare() and the feedback phase

    # ---------------------------------------------- real-time iteration, as acados' RTI
    @property
    def holds(self) -> object | None:
        """The point the kernel's buffers hold (CompiledProblem.held)."""
        return self.compiled.held

    def prepare(self, initial: gtsam.Values, columns: tuple) -> bool:
        """The real-time iteration's preparation phase (RealTimeIteration.prepare)."""
        return self.rti.prepare(self, initial, columns)

    def discard(self) -> None:
        """Drop a prepared iteration (RealTimeIteration.discard)."""
        self.rti.discard(self)

    def run(
        self, initial: gtsam.Values | None, start: float, columns: tuple | None = None
    ) -> Outcome:
        """The optimisation from `initial`; `start` is the tick's start. `columns`, the kernel
        columns and controls `initial` was built from, spare reading them back out of it.
        `initial` None: from the prepared point (prepare())."""
        self.begin(columns)
        if initial is None:
            prepared = self.rti.prepared
            assert prepared is not None
            initial, done = prepared.values, prepared.done
            try:
                first = self.rti.feedback(self)
            except RuntimeError as e:  # even the damped step is singular: no plan from here
                return Outcome(initial, "diverged", done, solve_failure(e))
            run = self._optimise(initial, start, first=first, done=done)
            run.iterations += done
            return run
        self.discard()
        self.merit.reset()
        return self._optimise(initial, start)

    def begin(self, columns: tuple | None) -> None:
        """A run (or a preparation) starts: its phase timings zeroed; `columns`, the kernel
        columns and controls its initial point was built from (its first cost reads them)."""
        self.timings = dict.fromkeys(PHASES, 0.0)
        self._initial_columns = columns

    def cost(self, values: gtsam.Values) -> float:
        """Cost at `values` from one kernel call; the kernel's buffers then hold `values`."""
        t = time.perf_counter()
        if self._initial_columns is not None:  # the columns `values` was built from
            self.compiled.prepare_columns(*self._initial_columns, values)
            self._initial_columns = None
        else:
            self.compiled.prepare(values)
        return self._merit(t)

    def cost_step(self, values, base, delta) -> tuple:
        """values ⊞ delta and its cost, the kernel's columns retracted from `base` by the
        generated retraction (the chain solver's HeldStep: the trial is the kernel's new
        point)."""
        t = time.perf_counter()
        if isinstance(delta, HeldStep | np.ndarray):  # the trial is the kernel's new point
            trial = self.compiled.prepare_step(base, delta)
        else:
            trial = values.retract(delta)
            self.compiled.prepare_step(base, delta, trial)
        return trial, self._merit(t)

    def _refresh(self, values: gtsam.Values) -> float:
        """Cost at `values`, whose columns the kernel holds, after its parameters changed."""
        t = time.perf_counter()
        assert self.holds is values
        self.compiled.program.evaluate()
        return self._merit(t)

    def _merit(self, t: float) -> float:
        """The merit of the point the kernel was just evaluated at, the kernel phase's time
        since `t` counted."""
        cost = self.merit.evaluate(*self.compiled.measure())
        self.timings["kernel"] += time.perf_counter() - t
        return cost

    def _constraints_met(self, converged: bool = False) -> bool:
        """The model held and the hard factors within tolerance at the kernel's point;
        `converged`: the model held to a hundredth of its tolerance (1e-6 by default), as a
        converged solve holds it (Newton on the model converges quadratically: one more
        iteration, if any)."""
        tol = self.cfg.dynamics_tolerance * (0.01 if converged else 1.0)
        if self.merit.defect() > tol:
            return False
        al = self.multipliers
        return al is None or al.measure(self.compiled.program.residual) <= al.tolerance

    def _update_multipliers(self, values: gtsam.Values) -> float:
        """λ and ρ updated at `values` (the kernel's point); the cost there under the new ones."""
        assert self.multipliers is not None and self.holds is values
        self.multipliers.update(self.compiled.program.residual)
        return self._refresh(values)

    def _linearize(self, values, prior: bool = True):
        """The linearised graph at `values`, which the last cost evaluation must have been at
        (`prior` False: the x_0 prior's rows zeroed, a prepared tick's; the chain solver is
        told so, since it holds the prior's constant Jacobian entries itself)."""
        assert self.holds is values
        t = time.perf_counter()
        if self.riccati is not None:
            self.riccati.linearize(prior)
            self.timings["linearize"] += time.perf_counter() - t
            return self.riccati
        try:
            return self.compiled.linearize(values)
        finally:
            self.timings["linearize"] += time.perf_counter() - t

    def _evaluate(self, values: gtsam.Values, linearize: bool):
        error = self.cost(values)
        linear = self._linearize(values) if linearize and math.isfinite(error) else None
        return error, linear

    def _optimise(
        self, initial: gtsam.Values, start: float, first: tuple | None = None, done: int = 0
    ) -> Outcome:
        """`first`: (cost, step, linearisation) of the first iteration, already made (the
        feedback phase); `done`: the iterations its preparation made."""
        cfg = self.cfg
        if self.realtime:
            budget = cfg.iterations - done
        else:  # what its preparation left, and at least the feedback step
            budget = max(cfg.max_iterations - done, 1)
        return self._iterate(initial, start, budget, True, first)

    def _begin(self, initial: gtsam.Values, first: tuple | None) -> tuple:
        """(cost, first step or None, linearised graph) at `initial`: evaluated and
        linearised here, or the prepared feedback phase's `first`."""
        if first is not None:
            return first
        error, linear = self._evaluate(initial, linearize=True)
        return error, None, linear

    def _extra_iterations(self, extras: bool) -> int:
        """Realtime mode's constraint iterations: up to constraint_iterations more while a
        hard factor is beyond its tolerance or the plan's dynamics defect beyond
        dynamics_tolerance (a tick far from every constraint, whose steps leave the model
        held, costs what soft mode's does)."""
        held = self.multipliers is not None or self.compiled.exact is not None
        hard = extras and held and self.realtime
        return self.cfg.constraint_iterations if hard else 0

    def _iterate(
        self,
        initial: gtsam.Values,
        start: float,
        budget: int,
        extras: bool,
        first: tuple | None = None,
    ) -> Outcome:
        """Up to `budget` iterations (and, with `extras`, realtime mode's constraint
        iterations), each made by the step rule; the best point (by the merit) is reported."""
        cfg, realtime, rule, merit = self.cfg, self.realtime, self.rule, self.merit
        deadline = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None

        def late() -> bool:
            return deadline is not None and time.perf_counter() - start > deadline

        values = initial
        error, step, linear = self._begin(initial, first)
        if not math.isfinite(error):
            return Outcome(initial, "diverged", 0, "cost is not finite at the initial guess", error)
        best_values, best_error, best_point = values, error, merit.at
        status = "ok" if realtime else "max_iterations"
        iterations, limit = 0, budget
        extra = self._extra_iterations(extras)
        rule.begin()
        try:
            while iterations < limit:
                if late():
                    status = "deadline"
                    break
                iterations += 1
                move: Move = rule.iterate(self, values, error, linear, step, late)
                step = None
                if move.kind == "failed":  # no step: the iteration did not happen
                    return Outcome(
                        best_values, "diverged", iterations - 1, move.message, best_error
                    )
                if move.kind == "late":
                    status = "deadline"
                    break
                if move.kind == "stop":
                    break
                if move.kind == "spent":
                    continue
                previous, error, values = move.previous, move.error, move.values
                if move.rejudge:
                    best_error = merit.of(best_point)
                if not math.isfinite(error):
                    return Outcome(
                        best_values, "diverged", iterations, "cost became non-finite", error
                    )
                if move.best or error <= best_error:
                    best_values, best_error, best_point = values, error, merit.at
                if not realtime and self.unchanged(previous, error) and self._constraints_met(True):
                    status = "converged"
                    break
                if iterations >= budget:
                    # past the budget: one more iteration at a time while a hard row or the
                    # model is beyond its tolerance, up to the constraint iterations
                    if iterations >= budget + extra or self._constraints_met():
                        break
                    limit = iterations + 1
                # hard factors: realtime mode's base iterations keep the tick's multipliers
                # (their update is the solver's) and each extra one updates them; converge mode
                # every one
                update = not realtime or iterations >= budget
                if self.multipliers is not None and error <= previous and update:
                    # the Lagrangian changes: the best so far is judged under the new one
                    error = self._update_multipliers(values)
                    best_values, best_error, best_point = values, error, merit.at
                linear = self._linearize(values)  # only the accepted step is linearised
        finally:
            rule.end()
        return Outcome(best_values, status, iterations, "", best_error)

    def solve_linear(self, linear):
        """The undamped step from the linearisation (a damped one where it is nearly
        singular); RuntimeError if even that fails."""
        t = time.perf_counter()
        if self.riccati is not None:
            try:
                return self.riccati.solve(0.0)
            except RuntimeError:  # a nearly singular stage: one damped step, as below
                return self.riccati.solve(1e-3)
            finally:
                self.timings["elimination"] += time.perf_counter() - t
        try:
            return self.eliminate(linear)
        except RuntimeError:
            # a nearly singular system (e.g. a state far outside what the weights expect):
            # take one damped step, as Levenberg-Marquardt would, instead of giving up
            damped = linear.clone()
            for key, dim in self.dims.items():
                damped.add(
                    gtsam.JacobianFactor(key, 1e-3 * np.eye(dim), np.zeros(dim), self.unit[dim])
                )
            return self.eliminate(damped)
        finally:
            self.timings["elimination"] += time.perf_counter() - t

    def eliminate(self, linear: gtsam.GaussianFactorGraph) -> gtsam.VectorValues:
        # sequential elimination along the fixed COLAMD ordering: ~7 % faster here than the
        # multifrontal default (a chain has nothing for the Bayes tree's cliques to gain)
        return linear.eliminateSequential(self._ordering).optimize()

    def unchanged(self, previous: float, error: float) -> bool:
        """The merit moved from `previous` to `error` within the convergence tolerances (either
        way): converge mode's test for the end, and the line search's for a full step at the
        optimum."""
        cfg = self.cfg
        change = abs(previous - error)
        return change <= cfg.absolute_tolerance or (
            previous > 0 and change / previous <= cfg.relative_tolerance
        )
