"""Receding horizon: set x_0, shift the warm start, update reference and obstacles, optimise.

`Solver(problem).solve(state, t)` never raises for numerical trouble: a NaN/inf state gives
status `invalid_state`, a failed linear solve or non-finite cost gives `diverged`. Malformed
input (unknown component, wrong length, non-unit quaternion, unknown obstacle) raises
`service.errors.InputError`, which a server turns into an ErrorReply. `prepare(t)` before a
solve at t does all but its last iteration ahead of the state (real-time iteration)."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np

from schemas.messages import Detail, ObstacleUpdate, Solution
from schemas.problem import Problem
from service import parameters
from service.augmented_lagrangian import Multipliers
from service.errors import InputError
from service.flyable import refly
from service.graph import CompiledProblem, Point, compile_problem
from service.obstacles import ObstacleField
from service.optimizer import Optimizer, Outcome
from service.reference import ReferenceTrajectory, stack
from service.report import Reporter
from service.wire import parse_state

MAX_TIME = 1e9  # s: |t| beyond this is refused (t + dt must still differ from t)


class Solver:
    """One compiled problem and its receding-horizon state (warm start, obstacle estimates)."""

    def __init__(self, problem: Problem, backend: str = "auto", keys_from: int = 0):
        self.problem = problem
        # keys_from: its graph's first symbol index (compile_problem), for a graph of several
        self.compiled: CompiledProblem = compile_problem(problem, backend, keys_from)
        self.program = self.compiled.program
        self.manifolds = self.compiled.manifolds
        # the window's flatness in this problem's kernels (None: not flat)
        self.reference = ReferenceTrajectory(problem, self.program.flat)
        self.obstacles = ObstacleField(problem.obstacles)
        self._previous: tuple[float, dict, np.ndarray] | None = None  # t, columns, controls
        self.factor_names = self.compiled.factor_names()
        # the hard factors' multipliers and penalties (empty without any: soft mode)
        self.multipliers = Multipliers(self.program, problem.solver)
        self._optimizer = Optimizer(self.compiled, problem.solver, self.multipliers)
        self._reporter = Reporter(self.compiled, self.multipliers)
        self._hinges = self._reporter.hinges
        self._shift: int | None = None  # the warm start's shift in steps, None: a cold start
        self.timings: dict[str, float] = {}  # the last solve's time per phase, ms
        # prepare(): (t, the Solution's reference and obstacles, the multipliers before)
        self._prepared: tuple | None = None
        # ProblemInfo.catalogue_id of this compiled problem, set by whoever serves it: every
        # Solution carries it, so an answer names the problem that computed it (issue 23)
        self.catalogue_id = ""

    # ----------------------------------------------------------------------------- inputs
    def set_obstacles(self, updates: list[ObstacleUpdate]) -> None:
        self._unprepare()
        self.obstacles.apply(updates)

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from a rollout of the reference (and
        the hard factors' multipliers from zero)."""
        self._unprepare()
        self._previous = None

    # ------------------------------------------------- real-time iteration (acados' RTI)
    def prepare(self, t: float) -> bool:
        """The preparation phase of a solve at time t (the next tick), before its state arrives:
        the reference, obstacles, warm start (x_0 at its prediction), every iteration but the
        last made there, and the last one linearised and eliminated down to x_0; a `solve` at
        this t without overrides then only adds the measured x_0 (docs/engine.md), any other
        discards it. False: nothing to prepare (no warm start to shift, a time off the grid)."""
        self._unprepare()
        p = self.problem
        N, dt = p.horizon.steps, p.horizon.dt
        s = self._warm_shift(t)
        if not s or abs(t) > MAX_TIME:  # a cold start, or no step on: nothing predicts x_0
            return False
        prev_cols = self._previous[1]
        x0 = {c: m.from_data(prev_cols[c][:, s]) for c, m in self.manifolds.items()}
        ref = self.reference.window_arrays(t, dt, N + 1)
        ref_controls = self.reference.controls_array(ref, N + 1, dt)
        predicted = self._predict_obstacles(t, None)
        parameters.set_times(self.program, p, self.reference, t)
        parameters.set_targets(self.program, self.manifolds, x0, ref, ref_controls)
        initial, columns = self._initial_values(x0, t, ref_controls)
        saved = self.multipliers.save() if self.multipliers else None
        if self.multipliers:
            self.multipliers.shift(self._shift or 0)
        self._prepared = (t, (ref, predicted), saved)  # the report's context (wire_context)
        if not self._optimizer.prepare(initial, columns):
            self._unprepare()
        return self._prepared is not None

    def _unprepare(self) -> None:
        """Drop a prepared iteration (its multiplier shift and the optimiser state it moved
        undone)."""
        if self._prepared is not None and self._prepared[2] is not None:
            self.multipliers.restore(self._prepared[2])
        self._prepared = None
        self._optimizer.discard()

    # ------------------------------------------------------------------------------ solve
    def solve(
        self,
        state: dict[str, list[float]],
        t: float = 0.0,
        obstacles: list[ObstacleUpdate] | None = None,
        reference: list[dict[str, list[float]]] | None = None,
        detail: Detail = "full",
    ) -> Solution:
        """The plan from `state` at time t, at `detail` (SolveRequest.detail; a lower level is
        judged as the full one is, and `expand` gives its full form later)."""
        start = time.perf_counter()
        p = self.problem
        N, dt = p.horizon.steps, p.horizon.dt
        if not (isinstance(t, int | float) and math.isfinite(t) and abs(t) <= MAX_TIME):
            # beyond this t + k dt no longer resolves the horizon's steps (and the warm start's
            # shift overflows): a time no clock gives
            raise InputError(
                "invalid_request", f"must be a finite time within ±{MAX_TIME:g} s", "t"
            )
        prepared = self._prepared  # prepare(t) made its first iteration: only x_0 is new
        override = bool(obstacles) or reference is not None
        if prepared is not None and (abs(prepared[0] - t) > 1e-9 or override):
            self._unprepare()
            prepared = None
        try:
            x0 = parse_state(p, state)
        except InputError as e:
            self._unprepare()
            if e.code != "non_finite":
                raise
            return self._invalid(t, start, e.message)
        if prepared is not None:
            self._prepared = None
            parameters.set_targets(self.program, self.manifolds, x0, None, None)
            run = self._optimizer.run(None, start)
            return self._finish(run, t, prepared[1], start, detail)
        ref = (
            stack(self._parse_reference(reference))
            if reference is not None
            else self.reference.window_arrays(t, dt, N + 1)
        )
        ref_controls = self.reference.controls_array(ref, N + 1, dt)
        predicted = self._predict_obstacles(t, obstacles)
        parameters.set_times(self.program, p, self.reference, t)
        parameters.set_targets(self.program, self.manifolds, x0, ref, ref_controls)
        initial, columns = self._initial_values(x0, t, ref_controls)
        if self.multipliers:  # they move on with the warm start, or start again with a cold one
            if self._shift is None:
                self.multipliers.reset()
            else:
                self.multipliers.shift(self._shift)
        run = self._optimizer.run(initial, start, columns)
        return self._finish(run, t, (ref, predicted), start, detail)

    @staticmethod
    def expand(solution: Solution) -> Solution:
        """A Solution of any detail at full detail (Reporter.expand): what a lower level left
        empty, built from what its solve kept, after the reply it was for."""
        return Reporter.expand(solution)

    def _finish(
        self, run: Outcome, t: float, context: tuple, start: float, detail: Detail
    ) -> Solution:
        """The report of an optimisation `run`, the warm start kept, the phases timed."""
        values, status, iterations, message = run.values, run.status, run.iterations, run.message
        report = time.perf_counter()
        al = self.multipliers
        if al:
            # the next tick's multipliers and penalties, at the optimiser's solution; the report
            # reads the violations this measures
            self.compiled.hold(values)
            al.update(self.program.residual)
        reflown = ""
        if status != "diverged":  # a plan off the model is flown again from its controls
            values, reflown = refly(self.compiled, values, t, self._reporter.box, al)
            if reflown and al:  # the violations of the plan reported, under the new multipliers
                self.compiled.hold(values)
                al.measure(self.program.residual)
        sol, plan = self._reporter.solution(
            values,
            status,
            iterations,
            t,
            context,
            start,
            message,
            detail,
            self.catalogue_id,
            reflown,
        )
        # the report copied the kernel's columns at the solution: the next tick's warm start
        self._previous = None
        if sol.status != "diverged" and plan is not None:
            columns, controls = plan
            self._previous = (t, dict(zip(self.problem.state, columns, strict=True)), controls)
        end = time.perf_counter()
        # per phase, ms: what `graphmpc bench --profile` prints
        phases = {k: v * 1e3 for k, v in self._optimizer.timings.items()}
        phases["report"] = (end - report) * 1e3
        phases["other"] = (end - start) * 1e3 - sum(phases.values())
        self.timings = phases
        return sol

    # ------------------------------------------------------------------------ internals
    def _parse_reference(self, reference: list[dict[str, list[float]]]) -> list[dict]:
        N = self.problem.horizon.steps
        if len(reference) != N + 1:
            raise InputError("invalid_request", f"reference needs {N + 1} states", "reference")
        out = []
        for k, r in enumerate(reference):
            out.append(parse_state(self.problem, r, f"reference[{k}]"))
        return out

    def _predict_obstacles(self, t: float, overrides: list[ObstacleUpdate] | None) -> dict:
        if not overrides and not self.obstacles.tracks:
            return {}  # no obstacle to predict (and no family reads one); an override is refused
        N, dt = self.problem.horizon.steps, self.problem.horizon.dt
        field = self.obstacles
        if overrides:
            # an override applies to this solve only: predict from a copy of the field
            field = ObstacleField(self.problem.obstacles)
            field.tracks = {n: type(tr)(**vars(tr)) for n, tr in self.obstacles.tracks.items()}
            field.apply(overrides)
        predicted = field.predict(t, dt, N + 1)
        radii = {n: tr.radius for n, tr in field.tracks.items()}
        parameters.set_obstacles(self.program, predicted, radii)
        return {n: (pos, field.tracks[n]) for n, (pos, _) in predicted.items()}

    def _initial_values(
        self, x0: dict, t: float, ref_controls: np.ndarray
    ) -> tuple[gtsam.Values | Point, tuple[list[np.ndarray], np.ndarray]]:
        """The shifted previous solution (the tail rolled on under the reference's feed-forward
        control, N x m), or a cold rollout from x0; built as kernel columns, then Values in one
        go. Returns the Values and the columns and controls they came from."""
        p = self.problem
        N, dt = p.horizon.steps, p.horizon.dt
        mans = self.manifolds
        cols = {c: np.empty((m.data, N + 1)) for c, m in mans.items()}
        U = np.empty((p.control_dim, N))
        self._shift = s = self._warm_shift(t)
        if s is not None:
            _, prev_cols, prev_U = self._previous
            for c in cols:
                cols[c][:, : N + 1 - s] = prev_cols[c][:, s:]
            U[:, : N - s] = prev_U[:, s:]
            if s > 0:
                U[:, N - s :] = ref_controls[N - s :].T
                self.program.roll_data(list(cols.values()), U, N - s, t + (N - s) * dt, dt)
        else:
            states = self._rollout(x0, ref_controls, t)
            for k, st in enumerate(states):
                for c, m in mans.items():
                    cols[c][:, k] = m.to_data(st[c])
            U[...] = ref_controls.reshape(N, -1).T
        for c, m in mans.items():
            cols[c][:, 0] = m.to_data(x0[c])
        columns = list(cols.values())
        if self._optimizer.riccati is not None:  # the chain solver iterates on kernel points
            return Point(columns, U), (columns, U)
        return self.compiled.values_from(columns, U), (columns, U)

    def _warm_shift(self, t: float) -> int | None:
        """Steps the previous solution shifts by for a solve at t; None: a cold start (no
        previous solution, `warm_start: none`, or t not within the horizon after it)."""
        p = self.problem
        if self._previous is None or p.solver.warm_start != "shift":
            return None
        steps = (t - self._previous[0]) / p.horizon.dt
        if not math.isfinite(steps) or not 0 <= round(steps) <= p.horizon.steps:
            return None
        return round(steps)

    def _rollout(self, x0: dict, controls: list[np.ndarray], t: float = 0.0) -> list[dict]:
        dt = self.problem.horizon.dt
        out = [x0]
        for k, u in enumerate(controls):
            out.append(self.program.step(out[-1], u, t + k * dt))
        return out

    def _residuals(self, values: gtsam.Values) -> dict[str, float]:
        """Whitened residual norm per named factor, from the kernel's rows at `values`."""
        norms = self._reporter.residuals(values)
        return dict(zip(self._reporter.names, norms.tolist(), strict=True))

    def _invalid(self, t: float, start: float, message: str) -> Solution:
        return Solution(
            status="invalid_state",
            t=t,
            controls=[],
            states=[],
            reference=[],
            obstacles=[],
            cost=None,
            iterations=0,
            solve_ms=(time.perf_counter() - start) * 1000.0,
            residuals={},
            message=message,
            catalogue_id=self.catalogue_id,
        )
