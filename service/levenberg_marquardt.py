"""Levenberg-Marquardt's loop over the same compiled kernel as Gauss-Newton (the Optimizer's
evaluation, linearisation and elimination): one damping value per decade, carried from tick to
tick, and the damped systems' priors built once per value."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np

LAMBDA_EXPONENTS = (-8, 8)  # damping 10^e, e an integer in this range
RETRIES = 4  # rejected trials of one iteration's step, as Gauss-Newton's line search halves


class LevenbergMarquardt:
    """The Levenberg-Marquardt half of `service.optimizer.Optimizer` (a mixin: it runs on the
    Optimizer's kernel plumbing and state)."""

    _lambda: int
    _damping: dict[int, gtsam.GaussianFactorGraph]

    def _levenberg_marquardt(
        self,
        initial: gtsam.Values,
        start: float,
        budget: int,
        extras: bool,
        first: tuple | None = None,
    ) -> tuple[gtsam.Values, str, int, str, float]:
        """Levenberg-Marquardt on the same kernel as Gauss-Newton: a rejected step costs one
        kernel call and raises the damping, and is retried (up to RETRIES times an
        iteration, as Gauss-Newton's line search halves), so a realtime tick makes its
        iterations' worth of accepted steps; the damping carries over from tick to tick.
        `budget`, `extras` and `first` (its first step, prepared) as in _gauss_newton."""
        cfg = self.cfg
        realtime = cfg.mode == "realtime"
        deadline = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None
        values = initial
        error, step, linear = self._begin(initial, first)
        if not math.isfinite(error):
            return initial, "diverged", 0, "cost is not finite at the initial guess", error
        status, iterations = ("ok" if realtime else "max_iterations"), 0
        lam, (lo, hi) = self._lambda, LAMBDA_EXPONENTS
        extra = self._extra_iterations(extras)
        limit = budget  # raised one at a time, up to budget + extra, while a hard row is violated
        trials = 0  # of this iteration's step, each rejection raising the damping
        self.steps = self.rejected = 0
        while iterations < limit or trials:  # a rejected trial retries, the last one too
            if deadline is not None and time.perf_counter() - start > deadline:
                status = "deadline"
                break
            if trials == 0:
                iterations += 1
            # beyond RETRIES rejections the iteration is spent
            trials = (trials + 1) % (RETRIES + 2)
            t = time.perf_counter()
            try:
                if step is not None:  # the prepared step (damped at this lam)
                    delta, step = step, None
                else:
                    delta = self._damped_step(linear, lam)
            except RuntimeError:
                lam = min(lam + 1, hi)
                continue
            finally:
                self.timings["elimination"] += time.perf_counter() - t
            if self.holds is not values:  # a rejected trial overwrote the kernel's columns
                error = self._cost(values)
            point = self.merit.at
            trial, trial_error = self._cost_step(values, self.compiled.snapshot(), delta)
            if self.merit.admit(point, self.merit.at):  # the step restores the model
                error, trial_error = self.merit.of(point), self.merit.of(self.merit.at)
            if not (math.isfinite(trial_error) and trial_error <= error):
                self.rejected += 1
                if lam >= hi:
                    break
                lam += 1
                continue
            trials, self.steps = 0, self.steps + 1
            previous, error, values = error, trial_error, trial
            lam = max(lam - 1, lo)
            if not realtime and self._converged(previous, error) and self._constraints_met(True):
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
        return values, status, iterations, "", error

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
