"""The bridge's failsafe and late-solve policy as a pure state machine.

No asyncio, no MAVSDK, no sockets, no clock: every input carries its own monotonic time, so
the table-driven tests in tests/unit/test_bridge_machine.py drive every transition directly.

Inputs, once per control tick (`tick`): the telemetry age, the measured position and heading,
whether the vehicle is in offboard, and the outcome of this tick's solve (`Solved` with its
solve time, `Failed`, or `Late`). Between ticks (`watch`): telemetry age and the time since a
setpoint was last sent. Stop requests (`stop`) and a stalled loop (`stalled`) from outside.

Outputs (`Step.command`): a `RateSetpoint` (the fresh plan's first control, or the previous
plan's control for the current time: the plan is time-indexed, control k applies over
[t0 + k dt, t0 + (k+1) dt)), an `AttitudeSetpoint` (level, current heading, hover thrust) once
the previous plan is older than `plan_max_age_s`, or a `Failsafe` (latched: the machine never
resumes a plan by itself). A late plan is never the reason a body rate is held: either the plan
says what the rate is for now, or the vehicle is told to level out. A vehicle flown by body
velocity (a rover, a boat: `px4: {setpoint: velocity_body}`) gets `VelocityBodySetpoint`s
instead, and standing still where the others level out.

States: no plan yet -> flying (fresh plans) <-> bridging (a late/failed solve: playback, then
the level attitude) -> failsafe (latched) on K bad solves in a row, stale telemetry, the
measured position diverging from the plan's prediction for now, a stalled loop, no setpoint
for too long, or a stop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from schemas.messages import USABLE_STATUSES, Solution
from service.bridge.policy import FAILSAFES, Policy
from service.bridge.records import BridgeStats
from service.bridge.setpoint import (
    AttitudeSetpoint,
    Edge,
    NedSetpoint,
    RateSetpoint,
    VelocityBodySetpoint,
)


@dataclass(frozen=True)
class HeldPlan:
    """The last plan flown, indexed by time: step 0 applies from t0 (monotonic s)."""

    controls: list[Mapping[str, Sequence[float]]]
    positions: list[Sequence[float]] | None  # predicted ENU p at t0 + k dt, k = 0..N
    t0: float
    dt: float
    offboard: bool  # adopted while the vehicle flew offboard (its prediction is meaningful)
    states: list[Mapping[str, Sequence[float]]] | None = None  # x_0..x_N, for the px4 mapping

    def age(self, now: float) -> float:
        return now - self.t0

    def step(self, now: float) -> int:
        return int(math.floor(self.age(now) / self.dt))

    def predicted_p(self, now: float) -> list[float] | None:
        """The plan's position for `now`, linear between its steps; None outside the plan."""
        if not self.positions:
            return None
        s = self.age(now) / self.dt
        k = int(math.floor(s))
        if s < 0 or k >= len(self.positions) - 1:
            return None
        a, b, f = self.positions[k], self.positions[k + 1], s - k
        return [float(a[i]) + f * (float(b[i]) - float(a[i])) for i in range(3)]


@dataclass(frozen=True)
class Observation:
    """What the vehicle told us at the start of a tick."""

    now: float  # monotonic s
    telemetry_age: float  # s (inf before the first sample)
    p: Sequence[float] | None = None  # measured ENU position
    yaw_deg: float = 0.0  # NED heading, deg, for the level attitude
    offboard: bool = True  # the vehicle flies our setpoints (else the pilot has not switched)


@dataclass(frozen=True)
class Solved:
    """A solve that returned: its solution, the time of the state it started from, its time."""

    solution: Solution
    measured_at: float  # monotonic s of the state in the request (the plan's t0)
    solve_s: float
    prepared: bool = False  # its first iteration was prepared before the state arrived


@dataclass(frozen=True)
class Failed:
    reason: str  # an exception, an unusable reply


@dataclass(frozen=True)
class Late:
    reason: str  # the solve did not return within the deadline (or one is still running)


Outcome = Solved | Failed | Late


@dataclass(frozen=True)
class Failsafe:
    policy: str
    reason: str


Command = RateSetpoint | AttitudeSetpoint | VelocityBodySetpoint | NedSetpoint | Failsafe | None


@dataclass(frozen=True)
class Step:
    """One decision: what to send, why, and the plan adopted (for records and the dashboard)."""

    command: Command
    reason: str = ""  # why this is not a fresh plan ("" when it is)
    adopted: Solution | None = None


def _positions(sol: Solution) -> list[Sequence[float]] | None:
    try:
        return [s["p"] for s in sol.states]
    except (KeyError, TypeError):
        return None


@dataclass
class Machine:
    """Owned by the bridge's loop (one thread); the guard thread reports a stall through a flag
    the loop reads, never by calling in."""

    policy: Policy
    edge: Edge
    stats: BridgeStats = field(default_factory=BridgeStats)
    latched: str | None = None
    reason: str = ""
    bad_in_row: int = 0
    plan: HeldPlan | None = None

    # -------------------------------------------------------------------------- inputs

    def tick(self, obs: Observation, outcome: Outcome | None) -> Step:
        """One control tick. outcome None: no solve this tick (fly the held plan)."""
        self.stats.ticks += 1
        if self.latched is not None:
            return Step(None, self.reason)
        if obs.telemetry_age > self.policy.telemetry_timeout_s:
            return self._latch(
                f"telemetry stale ({obs.telemetry_age:.2f} s > {self.policy.telemetry_timeout_s} s)"
            )
        diverged = self._divergence(obs)
        if diverged is not None:
            return diverged
        if outcome is None:
            return self._bridge(obs, "no solve this tick", count=False)
        if isinstance(outcome, Late):
            self.stats.deadline_misses += 1
            return self._bad(obs, outcome.reason)
        if isinstance(outcome, Failed):
            return self._bad(obs, outcome.reason)
        sol = outcome.solution
        if outcome.solve_s > self.policy.period_s:
            # It returned, but after its deadline: its plan starts from a state already old.
            self.stats.deadline_misses += 1
            ms = self.policy.period_s * 1000
            return self._bad(obs, f"solve missed its {ms:.0f} ms deadline")
        if sol.status not in USABLE_STATUSES:
            return self._bad(obs, f"solve status {sol.status}: {sol.message}".rstrip(": "))
        try:
            sp = self.edge.rates(sol.controls[0], "plan", sol.states[0] if sol.states else None)
        except (ValueError, KeyError, IndexError, TypeError) as e:
            return self._bad(obs, f"unusable control: {e}")
        self.bad_in_row = 0
        self.stats.solves_ok += 1
        if outcome.prepared:
            self.stats.prepared_solves += 1
        if sol.status == "constraint_violation":
            self.stats.constraint_violations += 1
        if sol.dynamics_defect is not None:
            self.stats.max_dynamics_defect = max(
                self.stats.max_dynamics_defect, sol.dynamics_defect
            )
        if sp.projected:
            self.stats.projected += 1
        self.plan = HeldPlan(
            list(sol.controls),
            _positions(sol),
            outcome.measured_at,
            self.policy.dt,
            obs.offboard,
            list(sol.states) if sol.states else None,
        )
        return Step(sp, "", sol)

    def watch(self, now: float, telemetry_age: float, since_sent: float) -> Failsafe | None:
        """Between ticks (a watchdog): stale telemetry, or no setpoint sent for too long."""
        if self.latched is not None:
            return None
        p = self.policy
        if telemetry_age > p.telemetry_timeout_s:
            return self._latch(
                f"telemetry stale ({telemetry_age:.2f} s > {p.telemetry_timeout_s} s)"
            ).command  # type: ignore[return-value]
        limit = max(p.max_failures * p.period_s, p.telemetry_timeout_s) + p.period_s
        if since_sent > limit:
            return self._latch(f"no setpoint sent for {since_sent:.2f} s").command  # type: ignore[return-value]
        return None

    def stalled(self, reason: str) -> Failsafe | None:
        """The loop did not tick for too long (seen by the guard thread): failsafe."""
        if self.latched is not None:
            return None
        return self._latch(reason).command  # type: ignore[return-value]

    def stop(self, policy: str | None = None) -> Failsafe | None:
        """The bridge is stopping: hover escalates to hold (nothing would stream it), a landing
        is never downgraded, the same failsafe is not commanded twice."""
        want = policy or self.policy.failsafe
        if want not in FAILSAFES:
            raise ValueError(f"failsafe must be one of {FAILSAFES}, got {want!r}")
        want = "hold" if want == "hover" else want
        if self.latched in (want, "land"):
            return None
        self.latched, self.reason = want, "bridge stopping"
        self.stats.failsafes += 1
        return Failsafe(want, "bridge stopping")

    def retune(self, policy: Policy | None = None, edge: Edge | None = None) -> None:
        """A swapped problem (new bounds, mass, hover thrust) or new knobs; the plan is kept."""
        self.policy = policy or self.policy
        self.edge = edge or self.edge

    # ------------------------------------------------------------------------ internals

    def _latch(self, reason: str, policy: str | None = None) -> Step:
        self.latched = policy or self.policy.failsafe
        self.reason = reason
        self.stats.failsafes += 1
        return Step(Failsafe(self.latched, reason), reason)

    def _divergence(self, obs: Observation) -> Step | None:
        plan = self.plan
        if plan is None or obs.p is None or not (obs.offboard and plan.offboard):
            return None
        pred = plan.predicted_p(obs.now)
        if pred is None:
            return None
        err = math.dist([float(x) for x in obs.p[:3]], pred)
        self.stats.max_divergence_m = max(self.stats.max_divergence_m, err)
        if err > self.policy.divergence_m:
            return self._latch(
                f"diverged from the plan ({err:.2f} m > {self.policy.divergence_m} m)"
            )
        return None

    def _bad(self, obs: Observation, reason: str) -> Step:
        self.stats.failures += 1
        self.bad_in_row += 1
        if self.bad_in_row >= self.policy.max_failures:
            return self._latch(f"{reason}; {self.bad_in_row} in a row")
        return self._bridge(obs, f"{reason} ({self.bad_in_row} in a row)", count=True)

    def _bridge(self, obs: Observation, reason: str, *, count: bool) -> Step:
        """No fresh plan: the held plan's control for now, or the level attitude."""
        plan = self.plan
        if plan is not None and 0.0 <= plan.age(obs.now) <= self.policy.plan_max_age_s:
            k = plan.step(obs.now)
            if k < len(plan.controls):
                try:
                    x = plan.states[k] if plan.states and k < len(plan.states) else None
                    sp = self.edge.rates(plan.controls[k], "playback", x)
                except (ValueError, KeyError, IndexError, TypeError):
                    sp = None
                if sp is not None:
                    self.stats.playback_ticks += 1
                    if sp.projected:
                        self.stats.projected += 1
                    return Step(sp, reason)
        self.stats.attitude_ticks += 1
        return Step(self.edge.level(obs.yaw_deg, "attitude_hold"), reason)
