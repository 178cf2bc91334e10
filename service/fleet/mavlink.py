"""`graphmpc run A.yaml B.yaml ... --mavlink`: the fleet flown as `graphmpc run` flies one
vehicle over MAVLink, each vehicle on its own MAVLink simulator (the ground vehicle or the
quadrotor, service/sim) and its own MAVSDK bridge in offboard, at real time.

What differs from the in-process fleet (service/fleet/run.py): nothing ticks the vehicles in
turn. Each bridge ticks on its own plan clock, as it would on its own vehicle; the clocks share
one time 0 (`ClockOrigin`: the first bridge in offboard sets it), because a neighbour's plan is
read on its own t. The fleet is measured from the simulators' true positions, sampled every
control period of wall time.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from schemas.problem import Problem
from service.fleet.run import FleetRecord, SolveTally, _FleetStatus

LAND_TIMEOUT_S = 20.0  # bounded wait for every vehicle to be on the ground at the end


def refusal(problems: list[Problem], speed: float) -> str | None:
    """Why these problems cannot fly as a fleet over MAVLink (None: they can)."""
    from service.commands.run import _flies_over_mavlink

    if speed != 1.0:
        return "--mavlink flies in real time: --speed must be 1"
    off = [p.name for p in problems if not _flies_over_mavlink(p)]
    if off:
        return (
            f"--mavlink: {', '.join(off)} cannot fly through the bridge (no px4 mapping the "
            "MAVLink simulator flies; docs/px4.md): run the fleet without --mavlink"
        )
    return None


def _timed_solve(solve: Callable, record: FleetRecord) -> Callable:
    def timed(request):  # noqa: ANN001, ANN202 - SolveRequest -> SolveReply
        t0 = time.perf_counter()
        try:
            return solve(request)
        finally:
            record.tick_ms.append((time.perf_counter() - t0) * 1e3)

    return timed


def fly_over_mavlink(
    args: Any,
    problems: list[Problem],
    services: list[Any],
    record: FleetRecord,
    goals: list,
    rate: float,
    stop: Any,
    solves: dict[str, SolveTally],
    publish: Callable[[Any, str], Any],
) -> tuple[int, dict[str, int], dict[str, int]]:
    """Start a simulator and a bridge per vehicle, sample the fleet until `args.duration` of
    plan time (or Ctrl-C / `stop`), land every vehicle. Returns the exit code, and per vehicle
    the control periods it spent in a failsafe and the controls its simulator clipped."""
    from service.bridge.clock import ClockOrigin
    from service.commands.run import StatusLine, bridge_for, start_simulator
    from service.processes import free_udp_port

    origin = ClockOrigin()
    sims: list[Any] = []
    handles: list[Any] = []
    failsafe_periods = {p.name: 0 for p in problems}
    code = 0
    try:
        # every claim first: a claim builds the network solves' solver in this process (its
        # CasADi functions hold the GIL for ~0.5 s), which made the first bridge in offboard
        # miss three 100 ms deadlines in a row and hold (four rovers, 02:22)
        claimed = []
        for problem, svc in zip(problems, services, strict=True):
            inst = svc.instances[problem.name]
            solve = solves[problem.name].counting(inst.claim("bridge"))
            claimed.append((_timed_solve(solve, record), inst.prepare))
        ports = []
        for problem in problems:
            ports.append(free_udp_port())
            sim, label = start_simulator(args, problem, {}, ports[-1])
            sims.append(sim)
            print(f"graphmpc run: {problem.name}: {label} on udp {ports[-1]}", flush=True)
        for problem, svc, solve, port in zip(problems, services, claimed, ports, strict=True):
            publish_to = publish(svc, problem.name)
            handles.append(bridge_for(args, problem, solve, port, publish_to, rate, origin))
        line = StatusLine(sys.stdout)
        start = time.monotonic()
        period = 1.0 / rate
        while not stop.wait(period):
            if origin.t0 is None:  # no vehicle in offboard yet: nothing flies
                continue
            t = time.monotonic() - origin.t0
            positions = [_position(s.snapshot(), g) for s, g in zip(sims, goals, strict=True)]
            record.ticks += 1
            record.observe(t, positions, goals)
            record.wall_s = time.monotonic() - start
            for p, h in zip(problems, handles, strict=True):
                if h.status.state == "failsafe":
                    failsafe_periods[p.name] += 1
            line.show(_status(handles, record), {"mode": "FLEET"}, record.wall_s)
            if args.duration is not None and t >= args.duration:
                break
            if not all(h.running for h in handles):
                code = 1
                break
    except KeyboardInterrupt:
        pass
    finally:
        for h in handles:
            h.stop(failsafe="land")
        end = time.monotonic() + LAND_TIMEOUT_S
        while sims and time.monotonic() < end:
            if all(s.snapshot()["on_ground"] for s in sims):
                break
            time.sleep(0.1)
        for s in sims:
            s.stop()
    clipped = {
        p.name: int(s.snapshot().get("clipped", 0)) for p, s in zip(problems, sims, strict=True)
    }
    return code, failsafe_periods, clipped


def _position(snapshot: dict, goal: np.ndarray | None) -> np.ndarray:
    """The simulator's true position in the problem's dimension (a ground vehicle's x, y)."""
    p = np.asarray(snapshot["p"], dtype=float)
    d = goal.size if goal is not None else (2 if snapshot.get("on_ground") and p[2] == 0 else 3)
    return p[:d]


def _status(handles: list[Any], record: FleetRecord) -> _FleetStatus:
    errs = [e for e in record.goal_error_m.values() if e is not None]
    failing = [h.status.failsafe for h in handles if h.status.state == "failsafe"]
    return _FleetStatus(
        state="fleet",
        tick_hz=min(h.status.tick_hz for h in handles),
        solve_ms=max(h.status.solve_ms for h in handles),
        tracking_error_m=max(errs) if errs else None,
        clearance_m=record.min_distance_m if np.isfinite(record.min_distance_m) else None,
        failsafe=failing[0] if failing else None,
    )
