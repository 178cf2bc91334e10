"""Unwhitened violation of the hinge rows (constraints) of a solved horizon.

A hinge row is max(g, 0): zero where its constraint holds. The kernel holds it whitened (divided
by its sigma); here it is taken back to the constraint's own units (control_bounds: the control's
unit; geofence, cbf, vcbf, barrier: the CBF condition -(dh/dt + alpha h); inequality: the
expression's unit) so a tolerance means the same whatever sigma the file gives. A Solution whose
worst row exceeds `solver.violation_tolerance` has status `constraint_violation`. Hard rows
(`hard: true`) are measured by service/augmented_lagrangian.py against constraint_tolerance.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from schemas.factors import HINGE_KINDS

if TYPE_CHECKING:
    from service.compiler.program import Program


class HingePlan:
    """Per hinge family of a Program: its stage rows, steps and the sigmas that unwhiten them."""

    def __init__(self, program: Program):
        self.program = program
        self.entries: list[tuple[slice, np.ndarray, np.ndarray, list[tuple[str, slice]]]] = []
        for i, fam in enumerate(program.families):
            if not fam.hinge or fam.hard or fam.kind not in HINGE_KINDS:  # hard: their own
                continue
            offset = program.offsets[i]
            diag = np.diag(np.asarray(fam.whiten, dtype=float)).copy()
            sigma = np.where(np.abs(diag) > 0, 1.0 / np.where(diag == 0, 1.0, diag), 0.0)
            rows = slice(offset, offset + fam.rows)
            steps = np.asarray(fam.steps)
            self.entries.append((rows, steps, sigma[:, None], list(fam.names)))

    def worst(self, residual: np.ndarray, tolerance: float, limit: int = 5):
        """(largest violation, [(name, violation)] of the worst rows beyond tolerance)."""
        top = 0.0
        over: list[tuple[float, str]] = []
        for rows, steps, sigma, names in self.entries:
            raw = np.abs(residual[rows][:, steps]) * sigma  # rows x steps, constraint units
            if raw.size == 0:
                continue
            m = float(np.max(raw))
            if not np.isfinite(m):
                m = float("inf")
            top = max(top, m)
            if m <= tolerance:
                continue
            for template, sl in names:
                per_step = np.max(raw[sl], axis=0)
                for j in np.nonzero(per_step > tolerance)[0]:
                    over.append((float(per_step[j]), template.format(k=int(steps[j]))))
        over.sort(key=lambda e: -e[0])
        return top, [(n, v) for v, n in over[:limit]]


def describe(worst: list[tuple[str, float]], tolerance: float) -> str:
    rows = ", ".join(f"{n} = {v:.3g}" for n, v in worst)
    return f"constraints violated beyond {tolerance:g}: {rows}"
