"""A plan's per-factor residuals arranged as factor group × horizon step, with totals and the
active one-sided constraints."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from schemas.messages import ConstraintReport
from web.catalogue import Catalogue, kind_rank


@dataclass
class ResidualTable:
    groups: list[str]  # heatmap rows, e.g. dynamics, vcbf[ball], geofence[2]
    steps: int  # N; columns are steps 0..N
    values: np.ndarray  # (len(groups), N + 1); NaN where the group has no factor at that step
    names: list[list[str]]  # the factor name in each cell, "" where none
    totals: dict[str, float]  # per kind: its share of the cost, 0.5 * sum of squared residuals
    counts: dict[str, int]  # per kind: how many factors
    active: dict[str, list[int]] = field(default_factory=dict)  # hinge group -> steps with r > 0
    kind_of: dict[str, str] = field(default_factory=dict)  # group -> its kind
    hinge_kinds: frozenset[str] = frozenset()  # the one-sided kinds (cbf, speed_limit, …)
    hard_groups: frozenset[str] = frozenset()  # groups enforced as hard constraints
    constraints: dict[str, ConstraintReport] = field(default_factory=dict)  # by factor name
    unknown: int = 0  # residuals whose name the catalogue does not hold (not drawn)
    planes: dict[str, int] = field(default_factory=dict)  # geofence group -> plane index

    def hinge(self, group: str) -> bool:
        return self.kind_of.get(group, group) in self.hinge_kinds

    def hard(self, group: str) -> bool:
        return group in self.hard_groups

    def rank(self, group: str) -> tuple[int, str, str]:
        return (*kind_rank(self.kind_of.get(group, group)), group)

    @property
    def kinds(self) -> list[str]:
        return sorted(self.totals, key=kind_rank)


def build(
    residuals: dict[str, float],
    steps: int,
    catalogue: Catalogue,
    constraints: list[ConstraintReport] | None = None,
) -> ResidualTable:
    """Each residual in its catalogue entry's row (group) and column (step); names the catalogue
    does not hold (a plan of a problem swapped in since) are counted, not placed."""
    known = [(n, f) for n in residuals if (f := catalogue.get(n)) is not None]
    kind_of = {f.group: f.kind for _, f in known}
    groups = sorted(kind_of, key=lambda g: (*kind_rank(kind_of[g]), g))
    row = {g: i for i, g in enumerate(groups)}
    values = np.full((len(groups), steps + 1), np.nan)
    cells = [[""] * (steps + 1) for _ in groups]
    totals: dict[str, float] = {}
    counts: dict[str, int] = {}
    active: dict[str, list[int]] = {}
    for name, f in known:
        r = residuals[name]
        r = float(r) if r is not None and math.isfinite(r) else math.nan
        i, j = row[f.group], max(0, min(f.step, steps))
        values[i, j] = r
        cells[i][j] = name
        counts[f.kind] = counts.get(f.kind, 0) + 1
        if math.isfinite(r):
            totals[f.kind] = totals.get(f.kind, 0.0) + 0.5 * r * r
        else:
            totals.setdefault(f.kind, 0.0)
        if f.hinge and r > 0.0:
            active.setdefault(f.group, []).append(j)
    for g in active:
        active[g].sort()
    return ResidualTable(
        groups,
        steps,
        values,
        cells,
        totals,
        counts,
        active,
        kind_of,
        frozenset(f.kind for _, f in known if f.hinge),
        frozenset(f.group for _, f in known if f.hard),
        {c.name: c for c in constraints or ()},
        len(residuals) - len(known),
        {g: i for g, i in catalogue.plane_of.items() if g in row},
    )


def ranges(cols: list[int]) -> str:
    """[3, 4, 5, 9] → '3–5, 9': a compact list of steps for the status line."""
    out: list[str] = []
    start = prev = None
    for c in cols:
        if start is None:
            start = prev = c
        elif c == prev + 1:
            prev = c
        else:
            out.append(f"{start}–{prev}" if prev != start else f"{start}")
            start = prev = c
    if start is not None:
        out.append(f"{start}–{prev}" if prev != start else f"{start}")
    return ", ".join(out)


def active_summary(table: ResidualTable) -> str:
    """One line per active one-sided constraint group, or a note that none is active."""
    if not table.active:
        return "none"
    return "; ".join(
        f"{g} @ {ranges(cols)}"
        for g, cols in sorted(table.active.items(), key=lambda kv: table.rank(kv[0]))
    )


def active_planes(table: ResidualTable) -> set[int]:
    """Indices of geofence planes whose CBF is active at some step."""
    return {table.planes[g] for g in table.active if g in table.planes}
