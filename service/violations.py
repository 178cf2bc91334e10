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
        # every hinge row's sigma at the steps its family acts on, zero elsewhere: the common
        # case (nothing beyond tolerance) is one pass over the stage rows (a max rounds nothing,
        # so it is the loop's to the bit)
        self._sigma = None
        if self.entries:
            self._sigma = np.zeros((program.stage_rows, program.N + 1))
            for rows, steps, sigma, _ in self.entries:
                if steps.size:  # a family's steps are a range
                    self._sigma[rows, steps[0] : steps[-1] + 1] = sigma
            used = np.nonzero(self._sigma.any(axis=1))[0]
            self._band = slice(int(used[0]), int(used[-1]) + 1) if used.size else slice(0, 0)
            self._sigma = self._sigma[self._band]
            # per named row group (a family's template), its rows as a segment of the band:
            # one maximum.reduceat gives every name's per-step worst row
            groups = []  # (first row in the band, rows, template, the family's steps)
            for rows, steps, _, names in self.entries:
                for template, sl in names:
                    lo = rows.start + sl.start - self._band.start
                    hi = rows.start + sl.stop - self._band.start
                    if hi > lo:
                        groups.append((lo, hi, template, steps))
            cuts = sorted({0} | {b for lo, hi, _, _ in groups for b in (lo, hi)})
            self._cuts = np.array([c for c in cuts if c < self._sigma.shape[0]], dtype=np.intp)
            at = {c: j for j, c in enumerate(self._cuts.tolist())}
            self._groups = np.array([at[lo] for lo, _, _, _ in groups], dtype=np.intp)
            self._names = [(template, steps) for _, _, template, steps in groups]
            mask = np.zeros((len(groups), program.N + 1), dtype=bool)
            for g, (_, _, _, steps) in enumerate(groups):
                mask[g, steps] = True
            self._mask = mask

    def worst(self, residual: np.ndarray, tolerance: float, limit: int = 5):
        """(largest violation, [(name, violation)] of the worst rows beyond tolerance)."""
        if self._sigma is None:
            return 0.0, []
        with np.errstate(over="ignore", invalid="ignore"):  # past float range: the loop names it
            raw = np.abs(residual[self._band]) * self._sigma
            top = float(np.max(raw, initial=0.0))
        if top <= tolerance:
            return top, []
        if top == top:  # no NaN (a NaN row is inf to the loop below, and named by no step)
            return top, self._beyond(raw, tolerance, limit)
        return self._loop(residual, tolerance, limit)

    def _beyond(self, raw: np.ndarray, tolerance: float, limit: int) -> list[tuple[str, float]]:
        """The loop's list from the band's unwhitened rows `raw`: every name's per-step worst
        row beyond tolerance in (family, template, step) order, stably sorted worst first."""
        worst = np.maximum.reduceat(raw, self._cuts, axis=0)[self._groups]
        hit = (worst > tolerance) & self._mask
        g, k = np.nonzero(hit)
        values = worst[g, k]
        order = np.argsort(-values, kind="stable")[:limit]
        return [
            (self._names[g[i]][0].format(k=int(k[i])), float(values[i])) for i in order.tolist()
        ]

    def _loop(self, residual: np.ndarray, tolerance: float, limit: int):
        """worst() one family and name at a time (any row past float range)."""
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
