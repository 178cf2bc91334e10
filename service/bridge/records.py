"""What the bridge remembers: the latest telemetry, per-tick records and the running counters.

Plain data (no asyncio, no MAVSDK): the state machine updates the counters, the I/O loop the
telemetry and the tick history; both are read by status lines and tests.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.messages import Setpoint, Solution, Status
from service.bridge.setpoint import (
    AttitudeSetpoint,
    NedSetpoint,
    RateSetpoint,
    VelocityBodySetpoint,
)


@dataclass
class Telemetry:
    """Latest PX4 telemetry (NED/FRD as received) with its monotonic receive times."""

    position: list[float] | None = None
    velocity: list[float] | None = None
    q: list[float] | None = None
    rates: list[float] | None = None
    t_posvel: float = 0.0
    t_q: float = 0.0
    t_rates: float = 0.0
    mode: str = "UNKNOWN"
    armed: bool = False

    def age(self, now: float) -> float:
        """Age of the oldest of the streams the state needs (inf before the first sample)."""
        if self.position is None or self.q is None or self.rates is None:
            return math.inf
        return now - min(self.t_posvel, self.t_q, self.t_rates)


@dataclass
class TickRecord:
    """One control tick that flew a fresh plan, kept for status lines and tests."""

    t: float  # s on the bridge's plan clock
    wall: float  # monotonic s
    p: list[float]  # measured position, ENU
    ref_p: list[float] | None
    tracking_error_m: float | None
    clearance_m: float | None
    solve_ms: float
    status: str


@dataclass
class BridgeStats:
    """Counters since the start; the machine counts decisions, the I/O loop what it sent."""

    ticks: int = 0
    solves_ok: int = 0
    failures: int = 0  # failed or late solves, total
    deadline_misses: int = 0  # solves that missed the tick's deadline (part of failures)
    playback_ticks: int = 0  # ticks that flew the previous plan's control for the current time
    attitude_ticks: int = 0  # ticks that sent the level attitude (the plan too old or absent)
    projected: int = 0  # setpoints whose control was outside the problem's bounds, clipped
    constraint_violations: int = 0  # flown plans whose status was constraint_violation
    max_dynamics_defect: float = 0.0  # the largest dynamics defect of a flown plan
    failsafes: int = 0  # failsafes taken (latched; a stop after one can add a second)
    max_divergence_m: float = 0.0  # largest |measured p - plan's predicted p| seen in offboard
    setpoints_sent: int = 0
    prepared_solves: int = 0  # flown plans whose solve had been prepared (real-time iteration)
    prepares: int = 0  # preparations made between ticks (the worker's count)
    prepare_ms: float = 0.0  # the last preparation's time, ms (not part of any solve_ms)
    history: collections.deque[TickRecord] = field(
        default_factory=lambda: collections.deque(maxlen=20000)
    )


def tick_record(
    t: float,
    wall: float,
    p_enu: Sequence[float],
    sol: Solution,
    position: str = "p",
    dim: int = 3,
) -> TickRecord:
    """The record of a tick that flew `sol`: tracking error and nearest obstacle clearance.
    `position` names the state component the reference's position is in (dim 2: a planar
    pose, whose wire form starts with x, y)."""
    p = np.asarray(p_enu, dtype=float)
    ref = sol.reference[0].get(position) if sol.reference else None
    ref_p = list(ref[:dim]) if ref is not None else None
    err = float(np.linalg.norm(p[:dim] - np.asarray(ref_p))) if ref_p is not None else None
    clearance = None
    for ob in sol.obstacles:
        c = np.asarray(ob.positions[0], dtype=float)
        d = p[: c.size] - c
        if ob.shape == "cylinder":
            d = d[:2]
        gap = float(np.linalg.norm(d)) - ob.radius
        clearance = gap if clearance is None else min(clearance, gap)
    return TickRecord(t, wall, p.tolist(), ref_p, err, clearance, sol.solve_ms, sol.status)


def setpoint_message(
    sp: RateSetpoint | AttitudeSetpoint | VelocityBodySetpoint | NedSetpoint,
    t: float,
    catalogue_id: str = "",
) -> Setpoint | None:
    """The Setpoint published for what was sent (t on the plan clock); catalogue_id is that of
    the plan whose control a plan/playback setpoint is. None for a velocity or position
    setpoint, which the Setpoint message (rates, thrust, attitude) does not describe."""
    if isinstance(sp, VelocityBodySetpoint | NedSetpoint):
        return None
    if isinstance(sp, RateSetpoint):
        r = sp.rates_deg
        return Setpoint(
            t=t,
            roll_rate_deg_s=r[0],
            pitch_rate_deg_s=r[1],
            yaw_rate_deg_s=r[2],
            thrust=sp.thrust,
            source=sp.source,  # type: ignore[arg-type]
            projected=sp.projected,
            catalogue_id=catalogue_id if sp.source in ("plan", "playback") else "",
        )
    return Setpoint(
        t=t,
        roll_rate_deg_s=0.0,
        pitch_rate_deg_s=0.0,
        yaw_rate_deg_s=0.0,
        thrust=sp.thrust,
        source=sp.source,  # type: ignore[arg-type]
        kind="attitude",
        roll_deg=sp.roll_deg,
        pitch_deg=sp.pitch_deg,
        yaw_deg=sp.yaw_deg,
    )


def status_message(prev: Status, stats: BridgeStats, **kw: Any) -> Status:
    """The next Status: kw's fields (t, state, failsafe, reason, tick_hz, and optionally
    solve_ms, tracking_error_m, clearance_m, else the previous values) and the counters."""
    for name in ("solve_ms", "tracking_error_m", "clearance_m"):
        kw.setdefault(name, getattr(prev, name))
    return Status(
        instance=prev.instance,
        constraint_violations=stats.constraint_violations,
        max_dynamics_defect=stats.max_dynamics_defect,
        projected=stats.projected,
        deadline_misses=stats.deadline_misses,
        playback_ticks=stats.playback_ticks,
        attitude_ticks=stats.attitude_ticks,
        prepare_ms=stats.prepare_ms,
        prepared_solves=stats.prepared_solves,
        **kw,
    )
