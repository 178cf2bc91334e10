"""What a vehicle believes about its neighbours: their latest plans, checked, and the moving
obstacles they become in this horizon (docs/fleet.md).

Pure logic, no Zenoh (service/fleet/listener.py feeds it): a plan is read from its JSON (only the
fields needed: t, status, states), its positions taken from the neighbour's position component
(known from its ProblemInfo), checked (finite, in time, no faster than `speed_bound`) and kept,
newest per neighbour. For a solve at t the nearest neighbours fill the compiled slots, each as its
planned positions at this horizon's step times, interpolated on the plan's own time stamps, with
the velocity of the plan's segment and a safe distance that grows at `speed_bound` wherever the
plan is not believed: beyond its last state, and everywhere past `stale_after` once the plan is
that old. A neighbour whose liveliness token is gone for `drop_after` (wall clock) is dropped.
"""

from __future__ import annotations

import fnmatch
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError

from schemas import manifolds
from schemas.fleet import Neighbours, PlanView, wire_translation
from schemas.messages import USABLE_STATUSES, NeighbourHeard, NeighbourReport
from schemas.problem import Problem

log = logging.getLogger("graphmpc.fleet")
MAX_PLAN_BYTES = 1 << 20  # a plan of 400 steps of a 13-number state is ~100 kB
MAX_PLAN_STATES = 2000
# a plan's first time may lead this solve's t by this much (two clocks, one network hop) before
# it counts as implausible: a plan from the future comes from a clock that disagrees
FUTURE_SLACK_S = 0.25
# m/s of slack on the speed check: a plan's finite differences of an exact speed_bound motion
SPEED_SLACK = 1e-6

Window = tuple[np.ndarray, np.ndarray, np.ndarray]  # positions, velocities, safe distances


class BadPlanError(ValueError):
    """A plan not believed; `reason` is the counter it adds to (Neighbourhood.rejected)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Shape:
    """How to read a neighbour's plans: its position component, that component's manifold,
    and its horizon's dt (the time between a plan's states)."""

    component: str
    manifold: str
    dt: float
    catalogue_id: str = ""  # of the ProblemInfo it came from: a plan with another is re-read

    @classmethod
    def of(cls, problem: Problem, catalogue_id: str = "") -> Shape:
        if problem.position is None:
            raise ValueError(f"problem {problem.name} has no position: nothing to avoid")
        pos = problem.position
        return cls(pos, problem.state[pos], problem.horizon.dt, catalogue_id)


@dataclass(frozen=True)
class NeighbourPlan:
    instance: str
    t: float  # the plan's own t: its first state's time
    times: np.ndarray  # (K,)
    positions: np.ndarray  # (K, d)


def read_plan(instance: str, payload: bytes | str, shape: Shape, d: int) -> NeighbourPlan:
    """A Plan's JSON as the neighbour's positions over time, in this problem's position
    dimension d (a 3-D neighbour seen by a 2-D vehicle: its x, y; the other way: z = 0).
    BadPlanError `malformed`, `non_finite` or `unusable` (a failed solve's plan)."""
    if len(payload) > MAX_PLAN_BYTES:
        raise BadPlanError("malformed", f"plan of {len(payload)} bytes > {MAX_PLAN_BYTES}")
    try:
        msg = PlanView.model_validate_json(payload)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"]) or "plan"
        raise BadPlanError("malformed", f"{where}: {first['msg']}") from None
    cid, t, states, status = msg.catalogue_id, msg.t, msg.states, msg.status
    if shape.catalogue_id and cid and cid != shape.catalogue_id:
        # the neighbour swapped its problem: its position component or dt may have changed
        raise BadPlanError("other_problem", f"catalogue_id {cid[:12]}: not the problem known")
    if not math.isfinite(t):
        raise BadPlanError("non_finite", "t is not finite")
    if status not in USABLE_STATUSES:
        raise BadPlanError("unusable", f"status {status!r}: not a plan to fly")
    if not 2 <= len(states) <= MAX_PLAN_STATES:
        raise BadPlanError("malformed", f"states: 2 to {MAX_PLAN_STATES} states are needed")
    n = manifolds.wire_size(shape.manifold)
    rows = []
    for k, st in enumerate(states):
        value = st.get(shape.component)
        if value is None or len(value) != n:
            raise BadPlanError(
                "malformed", f"states[{k}].{shape.component}: {n} numbers ({shape.manifold})"
            )
        rows.append(wire_translation(shape.manifold, value))
    pos = np.asarray(rows, dtype=float)
    if not np.all(np.isfinite(pos)):
        raise BadPlanError("non_finite", "a planned position is not finite")
    if pos.shape[1] >= d:
        pos = pos[:, :d]
    else:
        pos = np.hstack([pos, np.zeros((pos.shape[0], d - pos.shape[1]))])
    times = float(t) + np.arange(pos.shape[0]) * shape.dt
    return NeighbourPlan(instance, float(t), times, pos)


def check_plausible(plan: NeighbourPlan, now: float, spec: Neighbours) -> None:
    """BadPlanError `implausible`: a plan that starts in this vehicle's future (a clock that
    disagrees) or moves faster than speed_bound between two of its states."""
    if plan.t > now + FUTURE_SLACK_S:
        raise BadPlanError(
            "implausible", f"plan t {plan.t:.3f} s is ahead of this solve's {now:.3f} s"
        )
    step = np.linalg.norm(np.diff(plan.positions, axis=0), axis=1)
    speed = step / np.diff(plan.times)
    k = int(np.argmax(speed))
    if speed[k] > spec.speed_bound + SPEED_SLACK:
        raise BadPlanError(
            "implausible",
            f"{speed[k]:.2f} m/s between states {k} and {k + 1} > speed_bound "
            f"{spec.speed_bound:g} m/s",
        )


def _position_at(plan: NeighbourPlan, t: float) -> np.ndarray:
    """The plan's position at t, as `window` puts it at its first point (linear between the
    plan's states, held before its first and after its last)."""
    times, pts = plan.times, plan.positions
    j = int(times.searchsorted(t, side="right")) - 1
    if j < 0:
        return pts[0]
    if j >= len(times) - 1:
        return pts[-1]
    w = (t - times[j]) / (times[j + 1] - times[j])
    return pts[j] + w * (pts[j + 1] - pts[j])


def window(plan: NeighbourPlan, t: float, dt: float, count: int, spec: Neighbours) -> Window:
    """The neighbour as a moving obstacle at t + k dt, k < count: its planned positions
    (linear between the plan's states, held before its first and after its last), the velocity
    of the plan's segment there (zero where held) and the safe distance, grown by speed_bound
    times the time since the plan stopped being believed (its end; t_plan + stale_after once it
    is stale)."""
    taus = t + np.arange(count) * dt
    times, pts = plan.times, plan.positions
    pos = np.column_stack([np.interp(taus, times, pts[:, j]) for j in range(pts.shape[1])])
    seg_vel = np.diff(pts, axis=0) / np.diff(times)[:, None]
    j = np.searchsorted(times, taus, side="right") - 1
    inside = (j >= 0) & (j < len(times) - 1)
    vel = np.zeros_like(pos)
    vel[inside] = seg_vel[j[inside]]
    believed_until = times[-1]
    if t - plan.t > spec.stale_after:
        believed_until = min(believed_until, plan.t + spec.stale_after)
    growth = spec.speed_bound * np.maximum(taus - believed_until, 0.0)
    return pos, vel, spec.safe_distance + growth


@dataclass
class _Neighbour:
    plan: NeighbourPlan | None = None
    gone_since: float | None = None  # wall clock when its liveliness token went away


class Neighbourhood:
    """The neighbours one vehicle avoids: safe from any thread (Zenoh callbacks offer plans and
    liveliness, the solve thread asks for windows)."""

    def __init__(
        self,
        spec: Neighbours,
        own_instance: str,
        d: int,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.spec, self.own, self.d, self.clock = spec, own_instance, d, clock
        self._lock = threading.Lock()
        self._known: dict[str, _Neighbour] = {}
        self._shapes: dict[str, Shape] = {}
        self._raw: dict[str, bytes | str] = {}  # the latest plan heard before its shape
        self.rejected: Counter[str] = Counter()  # reason -> plans ignored
        self.accepted = 0
        # t - t_plan of every plan a solve used (its plan clock's seconds): how old a
        # neighbour's plan is when it is avoided, the fleet's end-to-end latency in ticks
        self.ages: deque[float] = deque(maxlen=10000)
        # (instance, t_plan, clock()) when a plan was accepted and when a solve first used it:
        # with the publisher's clock, the delivery and publish-to-use latencies (fleet/run.py)
        self.heard: deque[tuple[str, float, float]] = deque(maxlen=10000)
        self.used: deque[tuple[str, float, float]] = deque(maxlen=10000)
        self._first_use: dict[str, float] = {}
        self.own_shape: Shape | None = None  # this vehicle's position component (slots.py)
        self.last_position: np.ndarray | None = None  # its latest, to order the slots by
        # which neighbour each compiled slot holds: a neighbour keeps its slot while it is among
        # the nearest, because a hard slot's multipliers and penalties are that neighbour's
        self.occupants: list[str | None] = [None] * spec.slots
        self.reassigned: list[int] = []  # slots the last windows() gave to another neighbour
        self.last_t: float | None = None  # the t of the last windows(): the last solve's

    def matches(self, instance: str) -> bool:
        return instance != self.own and any(
            fnmatch.fnmatchcase(instance, pat) for pat in self.spec.instances
        )

    def needs_shape(self) -> list[str]:
        """Instances heard from whose shape is not known yet (their ProblemInfo to fetch)."""
        with self._lock:
            return [i for i in self._raw if i not in self._shapes]

    def set_shape(self, instance: str, shape: Shape) -> None:
        with self._lock:
            self._shapes[instance] = shape
            raw = self._raw.pop(instance, None)
        if raw is not None:
            self.offer(instance, raw)

    def offer(self, instance: str, payload: bytes | str, now: float | None = None) -> bool:
        """A plan heard from `instance`: kept if believed (True), else counted in `rejected`.
        `now`: the plan clock's time, for the future check (default: the plan's own t, so only
        its speed is checked here; `windows` leaves out a plan ahead of the solve's t)."""
        if not self.matches(instance):
            return False
        with self._lock:
            shape = self._shapes.get(instance)
            if shape is None:
                self._raw[instance] = payload  # read once its ProblemInfo arrives
                return False
        try:
            plan = read_plan(instance, payload, shape, self.d)
            check_plausible(plan, plan.t if now is None else now, self.spec)
        except BadPlanError as e:
            if e.reason == "other_problem":
                with self._lock:  # read again once its new ProblemInfo is fetched
                    self._shapes.pop(instance, None)
                    self._raw[instance] = payload
                return False
            with self._lock:
                self.rejected[e.reason] += 1
                n = self.rejected[e.reason]
            if n in (1, 10, 100) or n % 1000 == 0:
                log.warning("%s: a plan of %s ignored (%s, %d so far): %s", self.own, instance,
                            e.reason, n, e)  # fmt: skip
            return False
        with self._lock:
            entry = self._known.setdefault(instance, _Neighbour())
            if entry.plan is None or plan.t >= entry.plan.t:  # an older plan arriving late: not
                entry.plan = plan
            self.accepted += 1
            self.heard.append((instance, plan.t, self.clock()))
        return True

    def record(self) -> dict:
        """Copies of the counters and event logs, taken under the lock: a listener thread may
        be adding to them (a fleet worker's trace, written while the other workers still
        publish, met `heard` mid-append: deque mutated during iteration)."""
        with self._lock:
            return {
                "accepted": self.accepted,
                "rejected": dict(self.rejected),
                "ages": list(self.ages),
                "heard": list(self.heard),
                "used": list(self.used),
            }

    def report(self, instance: str) -> NeighbourReport:
        """What `instance` (this vehicle's name on the wire) hears now: every neighbour heard
        (one whose ProblemInfo is still being read with no plan), its latest believed plan's t,
        whether that plan was stale at the last solve, its liveliness, its slot, and the plans
        believed and ignored by reason. Read-only: a dropped neighbour is removed by the next
        solve, not by a report."""
        t = self.last_t
        with self._lock:
            names = sorted(set(self._known) | set(self._raw))
            heard = []
            for name in names:
                entry = self._known.get(name, _Neighbour())
                t_plan = None if entry.plan is None else entry.plan.t
                stale = t is not None and t_plan is not None and t - t_plan > self.spec.stale_after
                slot = self.occupants.index(name) if name in self.occupants else None
                heard.append(
                    NeighbourHeard(
                        instance=name,
                        t_plan=t_plan,
                        stale=stale,
                        alive=entry.gone_since is None,
                        slot=slot,
                    )
                )
            return NeighbourReport(
                instance=instance,
                listening=True,
                t=t,
                slots=self.spec.slots,
                neighbours=heard,
                accepted=self.accepted,
                rejected=dict(self.rejected),
            )

    def alive(self, instance: str, present: bool) -> None:
        """A liveliness token of `instance` appeared (present) or went away."""
        if not self.matches(instance):
            return
        with self._lock:
            entry = self._known.setdefault(instance, _Neighbour())
            entry.gone_since = None if present else self.clock()

    def plans(self) -> dict[str, NeighbourPlan]:
        """The believed plans, the dropped neighbours removed."""
        now = self.clock()
        with self._lock:
            for name in [
                n
                for n, e in self._known.items()
                if e.gone_since is not None and now - e.gone_since > self.spec.drop_after
            ]:
                del self._known[name]
                self._raw.pop(name, None)
            return {n: e.plan for n, e in self._known.items() if e.plan is not None}

    def windows(
        self, t: float, dt: float, count: int, own_position: np.ndarray | None = None
    ) -> list[Window | None]:
        """One entry per compiled slot: the nearest neighbours (to own_position, at their first
        window point) as windows, None for an unused slot. A plan that starts ahead of t (by
        more than FUTURE_SLACK_S: a clock that disagrees) is left out.

        A neighbour among the nearest keeps the slot it had (`occupants`); one new to them
        takes a free slot, nearest first, and that slot is in `reassigned`. A hard barrier's
        multiplier and penalty belong to the neighbour its slot held: re-sorted every tick, the
        slots handed one neighbour's multipliers to another (issue 25)."""
        found = []
        self.last_t = t
        for name, plan in self.plans().items():
            if plan.t > t + FUTURE_SLACK_S:
                continue
            found.append((name, plan))
            with self._lock:
                self.ages.append(t - plan.t)
                if self._first_use.get(name) != plan.t:  # a plan's first solve: its latency
                    self._first_use[name] = plan.t
                    self.used.append((name, plan.t, self.clock()))
        if own_position is not None:
            # nearest first, by where each plan puts its vehicle at t (the window's first
            # point); only the slots' windows are made (16 rovers: 3 of 15 neighbours each)
            p = np.asarray(own_position, dtype=float)[: self.d]
            at = {name: _position_at(plan, t) for name, plan in found}
            found.sort(key=lambda np_: math.dist(at[np_[0]], p))
        spec = self.spec
        nearest = {n: window(plan, t, dt, count, spec) for n, plan in found[: spec.slots]}
        before = self.occupants
        after: list[str | None] = [n if n in nearest else None for n in before]
        for name in nearest:
            if name not in after:
                after[after.index(None)] = name
        self.occupants = after
        changed = zip(before, after, strict=True)
        self.reassigned = [i for i, (a, b) in enumerate(changed) if b is not None and a != b]
        return [None if n is None else nearest[n] for n in after]
