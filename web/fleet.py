"""Pairwise clearances of the vehicles on the network (docs/fleet.md), from their latest plans:
each instance's position at its plan's first state, read through the position component its
problem names (ProblemInfo, fetched once per instance)."""

from __future__ import annotations

import math
import threading

import numpy as np

from schemas.fleet import wire_translation
from schemas.load import ProblemError, parse_problem
from schemas.messages import Plan


def _translation(state: dict, where: tuple[str, str]) -> np.ndarray | None:
    """A plan state's position (its problem's position component), None without one."""
    component, manifold = where
    value = state.get(component)
    if value is None:
        return None
    try:
        return np.asarray(wire_translation(manifold, value), dtype=float)
    except ValueError:
        return None


def position_of(plan: Plan | None, where: tuple[str, str] | None) -> np.ndarray | None:
    """The plan's first planned position, None without one (no plan, no position, NaN)."""
    if plan is None or where is None or not plan.states:
        return None
    p = _translation(plan.states[0], where)
    return p if p is not None and np.all(np.isfinite(p)) else None


def planned_path(plan: Plan | None, where: tuple[str, str] | None) -> np.ndarray | None:
    """The plan's planned positions as (n, 3) points (a 2-D position at z = 0), None without a
    plan, a position or with a non-finite one."""
    if plan is None or where is None or not plan.states:
        return None
    rows = []
    for state in plan.states:
        p = _translation(state, where)
        if p is None:
            return None
        rows.append(np.pad(p[:3], (0, max(0, 3 - p.size))))
    path = np.asarray(rows)
    return path if np.all(np.isfinite(path)) else None


def clearances(shown: str, positions: dict[str, np.ndarray]) -> list[tuple[str, float]]:
    """Distance from `shown` to every other vehicle (positions compared in their common
    dimensions), nearest first; empty when `shown` has no position."""
    me = positions.get(shown)
    if me is None:
        return []
    out = []
    for name, p in positions.items():
        if name == shown:
            continue
        d = min(me.size, p.size)
        out.append((name, float(np.linalg.norm(me[:d] - p[:d]))))
    return sorted(out, key=lambda nd: nd[1])


def closest_pair(positions: dict[str, np.ndarray]) -> tuple[str, str, float] | None:
    names = sorted(positions)
    best = None
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            d = min(positions[a].size, positions[b].size)
            dist = float(np.linalg.norm(positions[a][:d] - positions[b][:d]))
            if best is None or dist < best[2]:
                best = (a, b, dist)
    return best


def fleet_line(shown: str, positions: dict[str, np.ndarray], most: int = 4) -> str:
    """The status panel's fleet line: the shown vehicle's nearest others and the fleet's
    closest pair; empty with fewer than two vehicles."""
    near = clearances(shown, positions)
    if not near:
        return ""
    parts = " · ".join(f"`{n}` {d:.2f} m" for n, d in near[:most])
    more = f" (+{len(near) - most})" if len(near) > most else ""
    line = f"**fleet** nearest: {parts}{more}"
    pair = closest_pair(positions)
    if pair is not None and len(positions) > 2:
        line += f" · closest pair `{pair[0]}`/`{pair[1]}` {pair[2]:.2f} m"
    return line


class FleetClearances:
    """Which component of each instance's plans is its position, learned from its ProblemInfo
    (`refresh`, from the dashboard's problem thread); `line` for the status panel."""

    def __init__(self, feed) -> None:  # noqa: ANN001 - a web.feed.Feed
        self.feed = feed
        self._lock = threading.Lock()
        self._where: dict[str, tuple[str, str] | None] = {}

    def refresh(self, timeout: float = 1.0) -> None:
        """Ask each instance not asked yet for its problem (one query each)."""
        for name in self.feed.instances():
            with self._lock:
                if name in self._where:
                    continue
            info = self.feed.problem(name, timeout=timeout)
            if info is None:
                continue  # asked again next time
            where = None
            try:
                problem = parse_problem(info.yaml, f"{name}/problem")
                if problem.position is not None:
                    where = (problem.position, problem.state[problem.position])
            except ProblemError:
                pass
            with self._lock:
                self._where[name] = where

    def run(self, stop: threading.Event, period: float = 1.0) -> None:
        """refresh() every `period` s until `stop` (the dashboard's fleet thread)."""
        while not stop.wait(period):
            self.refresh()

    def _plans(self):  # noqa: ANN202 - yields (name, Plan | None, where)
        """Each live instance whose position component is known, with its latest plan."""
        with self._lock:
            where = dict(self._where)
        for name, w in where.items():
            if w is not None and self.feed.alive(name):
                yield name, self.feed.channel(name, "plan").get()[1], w

    def positions(self) -> dict[str, np.ndarray]:
        out = {}
        for name, plan, w in self._plans():
            p = position_of(plan, w)
            if p is not None and math.isfinite(float(np.sum(p))):
                out[name] = p
        return out

    def paths(self, shown: str | None) -> dict[str, np.ndarray]:
        """Every other live vehicle's planned positions ((n, 3)), for the scene."""
        out = {}
        for name, plan, w in self._plans():
            path = None if name == shown else planned_path(plan, w)
            if path is not None:
                out[name] = path
        return out

    def line(self, shown: str | None) -> str:
        return "" if shown is None else fleet_line(shown, self.positions())
