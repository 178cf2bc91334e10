"""How one iteration of the optimiser's loop (service/optimizer.py) turns a linearisation into
the next point: Gauss-Newton's line search or Levenberg-Marquardt's damping. The loop owns the
budget, the deadline, convergence, the hard factors' multipliers and the best point; a rule
owns what one iteration tries, and says what came of it (a `Move`).

Both judge a trial by the merit (service/merit.py): the cost plus an exact penalty on the
dynamics defect, whose weight a full step that restores the model may raise (`admit`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import gtsam
import numpy as np

from service.graph import HeldStep, Point

if TYPE_CHECKING:
    from service.optimizer import Optimizer

LINE_SEARCH_STEPS = 4  # Gauss-Newton: the full step, then up to three halvings
LAMBDA_EXPONENTS = (-8, 8)  # Levenberg-Marquardt's damping 10^e, e an integer in this range
RETRIES = 4  # rejected trials of one iteration's step, as Gauss-Newton's line search halves


@dataclass
class Move:
    """What one iteration came to. `accepted`: `values` (merit `error`, from `previous`) is
    the new point; `rejudge`: the merit's penalty rose on the way, so the loop's best point is
    judged again under it; `best`: True, the point is the best so far whatever its merit says
    (a rule that only accepts descents), None, the loop compares. `spent`: nothing accepted,
    the point stays; `stop`: nothing more to try (damping at its ceiling); `late`: the
    deadline passed inside the iteration; `failed`: no step could be solved (`message`)."""

    kind: Literal["accepted", "spent", "stop", "late", "failed"]
    values: object = None
    error: float = math.nan
    previous: float = math.nan
    rejudge: bool = False
    best: bool | None = None
    message: str = ""


def solve_failure(e: Exception) -> str:
    """A failed linear solve's message: its error's first line."""
    text = str(e).strip()
    return f"linear solve failed: {text.splitlines()[0] if text else 'indeterminate'}"


class LineSearch:
    """Gauss-Newton: the undamped step, then backtracking: a hinge that switches on inside the
    full step can make it worse than where it started, so it is halved until the merit
    decreases (the last trial is taken whatever it is). A rule holds no reference to its
    optimiser (each call is given it): no cycle keeps a swapped-out problem's kernels loaded."""

    damping = 0.0  # the recursion's λ: none

    def begin(self) -> None:
        pass

    def end(self) -> None:
        pass

    def iterate(
        self, opt: Optimizer, values, error: float, linear, step, late: Callable[[], bool]
    ) -> Move:
        merit = opt.merit
        try:
            delta = step if step is not None else opt.solve_linear(linear)
        except RuntimeError as e:
            return Move("failed", message=solve_failure(e))
        previous, point = error, merit.at
        # the chain solver's iterate is a Point, the copy of the kernel's columns it was made
        # from (never written after): the base of every trial as it is; gtsam's: copied now
        base = (values.columns, values.controls) if isinstance(values, Point) else None
        base = base or opt.compiled.snapshot()
        rejudge = False
        for j in range(LINE_SEARCH_STEPS):
            trial, error = opt.cost_step(values, base, delta)
            if j == 0 and merit.admit(point, merit.at):
                # the full step restores the model: judged under the raised penalty
                previous, error = merit.of(point), merit.of(merit.at)
                rejudge = True
            if math.isfinite(error) and error <= previous:
                break
            if j == 0 and opt.unchanged(previous, error):
                # at the optimum a full step moves the merit within the convergence tolerances
                # either way (a hinge at its kink): it is taken as the best point, as acados'
                # full RTI step is, not halved three times (a kernel call each) and then
                # dropped for the point before it (and that point evaluated again to report)
                return Move("accepted", trial, error, previous, rejudge, best=True)
            _halve(delta)
        return Move("accepted", trial, error, previous, rejudge)


class Damping:
    """Levenberg-Marquardt: the step damped at 10^λ; a rejected trial costs one kernel call,
    raises λ and is retried within the iteration (up to RETRIES times, as the line search
    halves), an accepted one lowers it; λ carries over from tick to tick."""

    def __init__(self) -> None:
        self.exponent = -5  # 1e-5: gtsam's initial damping
        self._lam = self.exponent
        self._priors: dict[int, gtsam.GaussianFactorGraph] = {}
        self.steps = self.rejected = 0  # the last run's accepted and rejected trials

    @property
    def damping(self) -> float:
        """The damping the next step is solved with (a prepared tick's elimination uses it)."""
        return 10.0**self.exponent

    def begin(self) -> None:
        self._lam = self.exponent
        self.steps = self.rejected = 0

    def end(self) -> None:
        self.exponent = self._lam

    def iterate(
        self, opt: Optimizer, values, error: float, linear, step, late: Callable[[], bool]
    ) -> Move:
        merit = opt.merit
        lo, hi = LAMBDA_EXPONENTS
        for trial in range(RETRIES + 2):
            if trial and late():
                return Move("late")
            t = time.perf_counter()
            try:
                if step is not None:  # the prepared step (damped at this λ)
                    delta, step = step, None
                else:
                    delta = self.solve(opt, linear, self._lam)
            except RuntimeError:
                self._lam = min(self._lam + 1, hi)
                continue
            finally:
                opt.timings["elimination"] += time.perf_counter() - t
            if opt.holds is not values:  # a rejected trial overwrote the kernel's columns
                error = opt.cost(values)
            point = merit.at
            new, new_error = opt.cost_step(values, opt.compiled.snapshot(), delta)
            if merit.admit(point, merit.at):  # the step restores the model
                error, new_error = merit.of(point), merit.of(merit.at)
            if not (math.isfinite(new_error) and new_error <= error):
                self.rejected += 1
                if self._lam >= hi:
                    return Move("stop")
                self._lam += 1
                continue
            self.steps += 1
            self._lam = max(self._lam - 1, lo)
            return Move("accepted", new, new_error, error, best=True)
        return Move("spent")

    def solve(self, opt: Optimizer, linear, exponent: int):
        """The step at damping 10^exponent: the recursion damped, or gtsam's system with a
        prior per variable."""
        if opt.riccati is not None:
            return opt.riccati.solve(10.0**exponent)
        return opt.eliminate(self.damped(opt, linear, exponent))

    def damped(self, opt: Optimizer, linear: gtsam.GaussianFactorGraph, exponent: int):
        """linear + 10^exponent ‖δ‖²: one prior per variable, built once per damping value."""
        prior = self._priors.get(exponent)
        if prior is None:
            prior = gtsam.GaussianFactorGraph()
            root = math.sqrt(10.0**exponent)
            for key, dim in opt.dims.items():
                prior.add(key, root * np.eye(dim), np.zeros(dim), opt.unit[dim])
            self._priors[exponent] = prior
        damped = linear.clone()
        damped.push_back(prior)
        return damped


def _halve(delta) -> None:
    """A step halved in place (gtsam VectorValues, or the chain solver's HeldStep)."""
    if isinstance(delta, HeldStep):
        delta.scale *= 0.5
    elif isinstance(delta, np.ndarray):
        delta *= 0.5
    else:
        delta.scaleInPlace(0.5)
