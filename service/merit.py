"""The line search's measure of a point when the model is held exactly: the weighed cost plus
an exact (l1) penalty on the dynamics defect, f + μ‖c‖₁.

Every Gauss-Newton step satisfies the linearised dynamics (service/graph.py), so a full step
leaves a defect of second order: the step restores the model at the price of some cost. μ is
raised (never lowered within a solve) just enough that such a step, when it shrinks the defect,
is not taken for a bad one: the cost it gives up is what flying the model costs. Once the plan
is on the model (defect below a tenth of the tolerance), μ stays where it is and the search
judges the cost alone, as it did before (a hinge that switches on inside the step)."""

from __future__ import annotations

import numpy as np

from service.graph import CompiledProblem

GROWTH = 1.1  # μ's margin above the least value that admits the step


class Merit:
    def __init__(self, compiled: CompiledProblem, tolerance: float):
        self.compiled = compiled
        self.floor = 0.1 * tolerance  # a defect this small: the plan is on the model
        self.mu = 0.0
        self.at: tuple[float, float] = (0.0, 0.0)  # (cost, l1 defect) at the last evaluation

    def reset(self) -> None:
        self.mu = 0.0

    def evaluate(self, cost: float, defect: float) -> float:
        """The merit of the kernel's point, whose weighed cost is `cost` and dynamics defect's
        l1 norm `defect` (CompiledProblem.measure)."""
        self.at = (cost, defect)
        return self.of(self.at)

    def of(self, point: tuple[float, float]) -> float:
        return point[0] + self.mu * point[1]

    def admit(self, start: tuple[float, float], trial: tuple[float, float]) -> bool:
        """Raise μ so a full step from `start` to `trial` that shrinks the defect is a descent;
        True if it changed (the merits measured under the old μ are stale)."""
        (f0, c0), (f1, c1) = start, trial
        if c0 <= self.floor or not c1 < c0 or not f1 > f0 or not np.isfinite(f1):
            return False
        need = GROWTH * (f1 - f0) / (c0 - c1)
        if need <= self.mu:
            return False
        self.mu = need
        return True

    def defect(self) -> float:
        """The largest dynamics defect at the kernel's point (0 without exact rows)."""
        return self.compiled.largest_defect()
