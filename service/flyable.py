"""A plan the vehicle can fly, whatever the optimiser ended at.

With the model held exactly (the chain solver, or gtsam's constrained rows) every step keeps the
linearised dynamics, and a converged plan holds the model to 1e-6. A realtime tick whose hard
rows cannot all hold (a crowd a fleet's barriers make infeasible) is not converged: the
augmented Lagrangian's penalties climb, the steps grow, and the best iterate of the budget can
break the model by metres (a 16-rover meeting published plans at 74 m/s between states, which
its neighbours refused as implausible, and flew blind). Such a plan is no plan.

`refly` puts it back on the model: the plan's controls, projected onto the hard control box,
flown from x_0 through the model's own step (the integrator the dynamics rows use), so the
published states are what the vehicle does under the controls it is sent. The status stays
`constraint_violation` (the optimiser did not reach a plan that holds everything), and the rows
the re-flown plan violates are judged and named as any plan's are."""

from __future__ import annotations

import numpy as np

from service import violations
from service.augmented_lagrangian import Multipliers
from service.graph import CompiledProblem, Point


def refly(
    compiled: CompiledProblem,
    values: object,
    t: float,
    box: tuple[np.ndarray, np.ndarray] | None,
    multipliers: Multipliers | None = None,
) -> tuple[object, str]:
    """(`values`, "") if the kernel's plan at `values` holds the model within
    `dynamics_tolerance` and its controls are within `constraint_tolerance` of the hard `box`
    (lo, hi as m x 1 columns; None: no hard bounds), or the model is weighed (soft); else (the
    re-flown plan, made as the optimiser's points are, and a note for the Solution's message:
    "; "-separated parts naming what broke, and the hard rows the optimiser's plan violated as
    `multipliers` last measured them). The kernel holds `values` after this,
    not the returned point: the caller evaluates it (CompiledProblem.hold)."""
    if compiled.exact is None:  # a soft model: its defect is a weighed cost, not a failure
        return values, ""
    cfg = compiled.problem.solver
    compiled.hold(values)
    prog = compiled.program
    defect = compiled.largest_defect()
    U = prog.controls
    outside = 0.0
    if box is not None:
        outside = float(max(np.max(box[0] - U, initial=0.0), np.max(U - box[1], initial=0.0)))
    broken = defect > cfg.dynamics_tolerance
    if not (broken or outside > cfg.constraint_tolerance):  # NaN: the report names it
        return values, ""
    why = ["re-flown from x_0 with its controls, the optimiser's plan off the model or bounds"]
    if broken:
        size = np.abs(prog.residual[compiled.exact, : compiled.steps]).max(axis=0)
        why.append(
            f"dynamics[{int(np.argmax(size))}] defect {defect:.3g} > dynamics_tolerance "
            f"{cfg.dynamics_tolerance:g}"
        )
    worst = multipliers.worst() if multipliers else []
    if worst:
        why.append("hard " + violations.describe(worst, multipliers.tolerance))
    elif outside > cfg.constraint_tolerance:
        why.append(f"controls {outside:.3g} beyond their hard bounds")
    U = np.clip(U, box[0], box[1]) if box is not None else U.copy()
    columns = [c.copy() for c in prog.columns]
    prog.roll_data(columns, U, 0, t, compiled.problem.horizon.dt)
    if not all(np.isfinite(c).all() for c in columns):  # the model's own step left float range
        return values, ""
    if isinstance(values, Point):
        return Point(columns, U), "; ".join(why)
    return compiled.values_from(columns, U), "; ".join(why)
