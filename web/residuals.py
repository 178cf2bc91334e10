"""A plan's per-factor residuals arranged as factor group × horizon step, with totals and the
active one-sided constraints."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from web.names import DEFAULT, Names, group_rank, kind_rank, parse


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

    def hinge(self, group: str) -> bool:
        return self.kind_of.get(group, group) in self.hinge_kinds

    @property
    def kinds(self) -> list[str]:
        return sorted(self.totals, key=kind_rank)


def column(step: int | None, kind: str, steps: int) -> int:
    if step is None:
        return steps if kind == "terminal" else 0
    return max(0, min(step, steps))


def build(residuals: dict[str, float], steps: int, names: Names = DEFAULT) -> ResidualTable:
    """names: the problem's factor kinds, so a user-named inequality counts as one-sided."""
    parsed = [names.parse(n) for n in residuals]
    groups = sorted({f.group for f in parsed}, key=group_rank)
    row = {g: i for i, g in enumerate(groups)}
    values = np.full((len(groups), steps + 1), np.nan)
    cells = [[""] * (steps + 1) for _ in groups]
    totals: dict[str, float] = {}
    counts: dict[str, int] = {}
    active: dict[str, list[int]] = {}
    for f in parsed:
        r = residuals[f.name]
        r = float(r) if r is not None and math.isfinite(r) else math.nan
        i, j = row[f.group], column(f.step, f.kind, steps)
        values[i, j] = r
        cells[i][j] = f.name
        counts[f.kind] = counts.get(f.kind, 0) + 1
        if math.isfinite(r):
            totals[f.kind] = totals.get(f.kind, 0.0) + 0.5 * r * r
        else:
            totals.setdefault(f.kind, 0.0)
        if f.hinge and r > 0.0:
            active.setdefault(f.group, []).append(j)
    for g in active:
        active[g].sort()
    kind_of = {f.group: f.kind for f in parsed}
    hinge = frozenset(f.kind for f in parsed if f.hinge)
    return ResidualTable(groups, steps, values, cells, totals, counts, active, kind_of, hinge)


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
        for g, cols in sorted(table.active.items(), key=lambda kv: group_rank(kv[0]))
    )


def active_planes(table: ResidualTable) -> set[int]:
    """Indices of geofence planes whose CBF is active at some step (groups `geofence[i]`)."""
    out = set()
    for g in table.active:
        f = parse(g)  # `geofence[2]` parses with the plane index in the step slot
        if f.kind == "geofence" and f.step is not None:
            out.add(f.step)
    return out
