"""`graphmpc run A.yaml B.yaml ...`: a fleet of simulated vehicles, one service each.

Every vehicle gets its own graphmpc Service (its own Zenoh session: the first listens on the
run's endpoint, each further one on a free port of its own and connects to every one before it,
a full mesh on 127.0.0.1) and its own in-process vehicle (service.sim.inprocess: the problem's
own dynamics). The vehicles share one clock: one thread ticks them in turn every control period,
so their plans' time stamps are comparable, as a fleet's synchronised clocks make them. What
one vehicle knows of another comes only through Zenoh: the plans each publishes on
`graphmpc/@v1/<instance>/plan`, read by the others' `neighbours:` (docs/fleet.md).

The run measures what a fleet is judged by, from the plants' true positions every tick: the
minimum pairwise distance, the contacts (a pair closer than the sum of the radii), each
vehicle's distance to its goal; `--summary FILE` writes them as JSON, with every tick's positions
(`python -m bench.report.fleet` draws them).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas.messages import SolveReply, SolveRequest
from schemas.problem import HoverReference, LineReference, Problem, WaypointsReference

log = logging.getLogger("graphmpc.fleet")
ARRIVED_M = 0.3  # a vehicle within this of its goal has arrived (issue 25's goal)


def goal_of(problem: Problem) -> np.ndarray | None:
    """Where the reference ends: a line's end, the last waypoint, a hover point."""
    ref = problem.reference
    if isinstance(ref, LineReference):
        return np.asarray(ref.end, dtype=float)
    if isinstance(ref, WaypointsReference):
        return np.asarray(ref.points[-1].position, dtype=float)
    if isinstance(ref, HoverReference):
        return np.asarray(ref.position, dtype=float)
    return None


@dataclass
class FleetRecord:
    """What the fleet did, measured from the plants every tick."""

    names: list[str]
    contact_m: float
    t: float = 0.0
    wall_s: float = 0.0  # the flight's wall time: t / wall_s is the real-time factor reached
    ticks: int = 0
    late: int = 0
    undelivered: int = 0  # rounds whose plans had not all been heard within a control period
    min_distance_m: float = float("inf")
    min_pair: tuple[str, str] | None = None
    min_t: float | None = None
    contacts: int = 0  # pairs entering contact (closer than contact_m), each entry counted once
    arrived_t: dict[str, float | None] = field(default_factory=dict)
    goal_error_m: dict[str, float | None] = field(default_factory=dict)
    tick_ms: list[float] = field(default_factory=list)  # wall time of one vehicle's tick
    trace_t: list[float] = field(default_factory=list)  # every tick: t and each position
    trace: dict[str, list[list[float] | None]] = field(default_factory=dict)
    _touching: set[tuple[int, int]] = field(default_factory=set)

    def observe(self, t: float, positions: list[np.ndarray | None], goals: list) -> None:
        self.t = t
        self.trace_t.append(round(t, 6))
        for name, p in zip(self.names, positions, strict=True):
            self.trace.setdefault(name, []).append(None if p is None else p.round(4).tolist())
        for i in range(len(positions)):
            for j in range(i + 1, len(positions)):
                a, b = positions[i], positions[j]
                if a is None or b is None:
                    continue
                dist = float(np.linalg.norm(a - b))
                if dist < self.min_distance_m:
                    self.min_distance_m, self.min_t = dist, t
                    self.min_pair = (self.names[i], self.names[j])
                if dist < self.contact_m and (i, j) not in self._touching:
                    self._touching.add((i, j))
                    self.contacts += 1
                elif dist >= self.contact_m:
                    self._touching.discard((i, j))
        for name, p, g in zip(self.names, positions, goals, strict=True):
            err = None if p is None or g is None else float(np.linalg.norm(p - g[: p.size]))
            self.goal_error_m[name] = err
            if err is not None and err <= ARRIVED_M and self.arrived_t.get(name) is None:
                self.arrived_t[name] = t
            self.arrived_t.setdefault(name, None)

    def summary(self, hoods: dict[str, Any]) -> dict[str, Any]:
        ms = np.asarray(self.tick_ms) if self.tick_ms else np.zeros(1)
        return {
            "vehicles": self.names,
            "t": round(self.t, 6),
            "wall_s": round(self.wall_s, 3),
            "ticks": self.ticks,
            "late_rounds": self.late,
            "undelivered_rounds": self.undelivered,
            "min_distance_m": self.min_distance_m,
            "min_pair": list(self.min_pair) if self.min_pair else None,
            "min_t": self.min_t,
            "contact_distance_m": self.contact_m,
            "contacts": self.contacts,
            "arrived_t": self.arrived_t,
            "goal_error_m": self.goal_error_m,
            "tick_ms_p50": float(np.percentile(ms, 50)),
            "tick_ms_p99": float(np.percentile(ms, 99)),
            "neighbours": hoods,
            "trace": {"t": self.trace_t, "positions": self.trace},
        }


def contact_distance(problems: list[Problem]) -> float:
    """The sum of two bodies' radii (the neighbours' radius and own_radius; 0 without)."""
    out = 0.0
    for p in problems:
        if p.neighbours is not None:
            out = max(out, p.neighbours.radius + (p.neighbours.own_radius or 0.0))
    return out


def fly_fleet(args: argparse.Namespace, files: list[str]) -> int:
    from schemas.load import ProblemError, parse_problem
    from schemas.session import DEFAULT_ENDPOINT
    from service.commands.run import StatusLine, _check_inprocess, _flies_over_mavlink
    from service.processes import endpoint, free_port
    from service.server import Service
    from service.sim.inprocess import InProcessVehicle

    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s", stream=sys.stderr)
    problems: list[tuple[str, Problem, str]] = []
    over_px4: list[str] = []  # alone, `graphmpc run` flies these through PX4 and the bridge
    try:
        for f in files:
            text = Path(f).read_text()
            problem = parse_problem(text, f)
            if _flies_over_mavlink(problem):
                over_px4.append(problem.name)
            _check_inprocess(problem, args, {})
            problems.append((problem.name, problem, text))
    except OSError as e:
        print(f"graphmpc run: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    except ProblemError as e:
        print(e, file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"graphmpc run: {e}", file=sys.stderr)
        return 2
    names = [n for n, _, _ in problems]
    if len(set(names)) != len(names):
        print(f"graphmpc run: the fleet's problem names must differ: {names}", file=sys.stderr)
        return 2
    rates = {p.rate_hz() for _, p, _ in problems}
    rate = float(args.rate or max(rates))
    speed = float(args.speed)
    if not 0 < speed <= 100:
        print(f"graphmpc run: --speed must be in (0, 100], got {speed}", file=sys.stderr)
        return 2
    if not 0 <= args.routers <= len(problems):
        print(f"graphmpc run: --routers must be 0 to {len(problems)}", file=sys.stderr)
        return 2
    scheme = "tls" if args.secure else "tcp"
    first = args.listen or DEFAULT_ENDPOINT.replace("tcp/", f"{scheme}/", 1)
    worker = args.traces is not None  # one of --processes' workers: its vehicles, traced
    if args.processes != 1 and not worker:
        from service.fleet.processes import fly_workers, refusal

        if why := refusal(len(problems), args.processes, speed, args.mavlink):
            print(f"graphmpc run: {why}", file=sys.stderr)
            return 2
        return fly_workers(args, files, [p for _, p, _ in problems], rate, first)
    if worker and not args.join:
        print("graphmpc run: --traces (a worker of --processes) needs --join", file=sys.stderr)
        return 2
    if args.mavlink:
        from service.fleet.mavlink import fly_processes, refusal

        if why := refusal([p for _, p, _ in problems], speed, args.routers):
            print(f"graphmpc run: {why}", file=sys.stderr)
            return 2
        return fly_processes(args, files, [p for _, p, _ in problems], rate, first)
    stop = threading.Event()
    services: list[Any] = []
    vehicles: list[InProcessVehicle] = []
    routers: list[Any] = []
    dash = None
    try:
        routes = list(args.join) or _start_routers(
            args.routers, first, scheme, args.secure, routers
        )
        endpoints: list[str] = []
        for i, (name, problem, text) in enumerate(problems):
            # without routers: a full mesh of peers; with them: vehicle i a client of router
            # i mod N (routers standing for machines, joined to each other)
            here = first if i == 0 else endpoint(free_port(), scheme)
            try:
                if routes:
                    svc = Service(
                        [(name, problem, text)],
                        mode="client",
                        listen=[],
                        connect=[routes[i % len(routes)]],
                        secure=args.secure,
                    )
                else:
                    svc = Service(
                        [(name, problem, text)],
                        listen=[here],
                        connect=list(endpoints),
                        secure=args.secure,
                    )
                services.append(svc.start())
            except Exception as e:  # noqa: BLE001 - zenoh reports a taken port generically
                print(f"graphmpc run: cannot serve {name}: {e}", file=sys.stderr)
                return 2
            endpoints.append(here)
        if args.no_neighbours:
            for svc in services:  # the same problems and kernels; nobody listens
                for inst in svc.instances.values():
                    inst.stop_neighbours()
        if not args.no_dashboard:
            from service.commands.run import _start_dashboard

            dash = _start_dashboard(first, names[0], args.dashboard_port, args.secure)
        sent: dict[tuple[str, float], float] = {}  # (instance, plan t) -> when it was put
        solves = {name: SolveTally() for name in names}
        record = FleetRecord(names, contact_distance([p for _, p, _ in problems]))
        goals = [goal_of(p) for _, p, _ in problems]
        hear = "hearing each other" if not args.no_neighbours else "NOT hearing each other"
        where = f"{args.routers} routers, the first" if args.routers else "first service"
        traces = {}  # a worker's: each vehicle's record for the fleet (service/fleet/trace.py)
        for (name, problem, _), svc in zip(problems, services, strict=True):
            inst = svc.instances[name]
            solve, publish = inst.claim("sim"), svc.publisher(name)
            if worker:
                from service.fleet.trace import Trace

                trace = traces[name] = Trace(Path(args.traces) / f"{name}.trace", problem)
                solve, publish = trace.counting(solve), trace.publishing(publish, name)
            else:
                solve, publish = solves[name].counting(solve), _timed(publish, name, sent)
            vehicles.append(
                InProcessVehicle(
                    problem,
                    solve,
                    instance=name,
                    rate_hz=rate,
                    publish=publish,
                    plan_of=inst.plan,
                    wind=args.wind,
                    noise_std=args.noise,
                )
            )
        if over_px4:
            print(
                f"graphmpc run: {', '.join(over_px4)} flown in-process in a fleet (the "
                "problem's own dynamics; --mavlink flies them through the MAVSDK bridge)",
                flush=True,
            )
        print(
            f"graphmpc run: fleet of {len(vehicles)} in-process vehicles ({', '.join(names)}), "
            f"{hear}, at {rate:g} Hz x{speed:g}; {where} on {first}",
            flush=True,
        )
        hoods_of = (
            []
            if args.no_neighbours
            else [
                (svc.instances[n].neighbours, n)
                for (n, _, _), svc in zip(problems, services, strict=True)
            ]
        )
        delivered = _delivered([(h, n) for h, n in hoods_of if h is not None], names, sent)
        origin = None
        if worker:
            delivered = _always  # real time: a round never waits beyond its period anyway
            if args.start_file:
                origin = _started_at(args.start_file, names, stop)
                if origin is None:
                    print(f"graphmpc run: {args.start_file} did not appear", file=sys.stderr)
                    return 1
        code = _fly(
            vehicles,
            record,
            goals,
            rate,
            speed,
            args.duration,
            stop,
            StatusLine,
            delivered,
            origin,
            traces,
        )
        if worker:
            n = len(vehicles)
            for i, (v, svc) in enumerate(zip(vehicles, services, strict=True)):
                # its ticks (solve, plant, publish) as the one-process fleet times them
                ticks = record.tick_ms[i::n]
                extra = {"late_rounds": record.late, "wall_s": record.wall_s, "tick_ms": ticks}
                hood = svc.instances[v.instance].neighbours
                traces[v.instance].failsafe_periods = v.failures
                traces[v.instance].finish({"clipped": v.plant.clipped}, hood, extra)
            return code
        hoods = {}
        for (name, _, _), svc in zip(problems, services, strict=True):
            hood = svc.instances[name].neighbours
            if hood is not None:
                hoods[name] = neighbour_counts(hood.record(), sent)
        failsafes = {v.instance: v.failures for v in vehicles}
        clipped = {v.instance: v.plant.clipped for v in vehicles}
        tallies = {n: tally.summary() for n, tally in solves.items()}
        report(args.summary, record, hoods, tallies, failsafes, clipped, "failsafe (held) ticks")
        return code
    finally:
        if dash is not None:
            from service.processes import stop_process

            stop_process(dash)
        for svc in services:
            svc.close()
        for proc in reversed(routers):
            proc.stop()


def report(
    path: str | None,
    record: FleetRecord,
    hoods: dict[str, Any],
    tallies: dict[str, dict],
    failsafes: dict[str, int],
    clipped: dict[str, int],
    held: str,
) -> dict[str, Any]:
    """The fleet's last lines on stdout and its summary (written to `path`, if given)."""
    summary = record.summary(hoods)
    summary["solves"] = tallies
    summary["failsafes"] = failsafes
    summary["clipped"] = clipped
    print(
        f"graphmpc run: fleet stopped at t = {record.t:.1f} s; min pairwise distance "
        f"{record.min_distance_m:.3f} m ({' / '.join(record.min_pair or ())} at "
        f"t = {record.min_t or 0.0:.1f} s); {record.contacts} contacts (< "
        f"{record.contact_m:.2f} m); arrived (<= {ARRIVED_M} m): "
        + ", ".join(
            f"{n} {'-' if a is None else f'{a:.1f} s'}" for n, a in record.arrived_t.items()
        ),
        flush=True,
    )
    violated = sum(t["status"].get("constraint_violation", 0) for t in tallies.values())
    print(
        f"graphmpc run: {sum(sum(t['status'].values()) for t in tallies.values())} solves, "
        f"{violated} constraint_violation, {sum(failsafes.values())} {held}",
        flush=True,
    )
    if path:
        Path(path).write_text(json.dumps(summary, indent=1) + "\n")
    return summary


@dataclass
class SolveTally:
    """One vehicle's solves by status, and the worst of what a hard fleet can go wrong by: the
    plan's dynamics defect and its hard rows' violation (a neighbour barrier that cannot hold)."""

    status: dict[str, int] = field(default_factory=dict)
    max_defect: float = 0.0
    max_violation: float = 0.0
    max_first_violation: float = 0.0  # at step 0: the row the control applied now is held by
    reasons: dict[str, int] = field(default_factory=dict)  # a constraint_violation's, by kind

    def counting(self, solve: Callable[[SolveRequest], SolveReply]) -> Callable:
        """`solve`, counted."""

        def counted(request: SolveRequest) -> SolveReply:
            reply = solve(request)
            self.status[reply.status] = self.status.get(reply.status, 0) + 1
            if reply.status == "constraint_violation":
                for part in reply.message.split("; "):
                    # "dynamics[3] defect ...", "[hard ]constraints violated beyond 0.001:
                    # neighbour[0][3] = 0.2, ...": by the kind of its worst row
                    row = part.rsplit(": ", 1)[-1].split("[", 1)[0]
                    kind = ("hard " if part.startswith("hard") else "") + row
                    if part.startswith("re-flown"):  # service/flyable.py; its reasons follow
                        kind = "re-flown"
                    self.reasons[kind] = self.reasons.get(kind, 0) + 1
            if reply.dynamics_defect is not None and np.isfinite(reply.dynamics_defect):
                self.max_defect = max(self.max_defect, float(reply.dynamics_defect))
            for c in reply.constraints:
                self.max_violation = max(self.max_violation, float(c.violation))
                if c.name.endswith("[0]"):
                    self.max_first_violation = max(self.max_first_violation, float(c.violation))
            return reply

        return counted

    def summary(self) -> dict[str, Any]:
        return {
            "status": dict(self.status),
            "violated": dict(self.reasons),
            "max_dynamics_defect": self.max_defect,
            "max_hard_violation": self.max_violation,
            "max_hard_violation_step0": self.max_first_violation,
        }


def neighbour_counts(rec: dict, sent: dict | None = None) -> dict[str, Any]:
    """What a vehicle's Neighbourhood heard (`rec`, its record(): a copy, as a listener thread
    may still be adding to it): plans accepted and refused (by reason), their ages when used,
    and (with `sent`, the publish times, known in one process) the latencies."""
    ages = np.asarray(rec["ages"]) if rec["ages"] else np.zeros(1)
    out = {
        "accepted": rec["accepted"],
        "rejected": rec["rejected"],
        "plan_age_s_median": float(np.median(ages)),
        "plan_age_s_max": float(np.max(ages)),
    }
    if sent is not None:
        out |= plan_latencies(rec["heard"], rec["used"], sent)
    return out


def plan_latencies(heard, used, sent: dict) -> dict[str, float | None]:  # noqa: ANN001
    """From each plan's put (`sent`) to its acceptance (`heard`: delivery) and to the first
    solve that used it (`used`: publish_to_use), events (instance, t, monotonic)."""
    return _latencies("delivery", heard, sent) | _latencies("publish_to_use", used, sent)


def _timed(publish, name: str, sent: dict):  # noqa: ANN001, ANN202
    """`publish` that notes when each plan was put (monotonic: one clock in this process)."""

    def put(suffix: str, msg) -> None:  # noqa: ANN001
        if suffix == "plan":
            sent[(name, round(float(msg.t), 6))] = time.monotonic()
        publish(suffix, msg)

    return put


def _latencies(what: str, events, sent: dict) -> dict[str, float | None]:  # noqa: ANN001
    """Median, p99 and max ms from each plan's put to `events` (instance, t, monotonic)."""
    ms = [
        (at - sent[(inst, round(t, 6))]) * 1e3
        for inst, t, at in list(events)
        if (inst, round(t, 6)) in sent
    ]
    if not ms:
        return {f"{what}_ms_median": None, f"{what}_ms_p99": None, f"{what}_ms_max": None}
    a = np.asarray(ms)
    return {
        f"{what}_ms_median": float(np.median(a)),
        f"{what}_ms_p99": float(np.percentile(a, 99)),
        f"{what}_ms_max": float(np.max(a)),
    }


def _start_routers(n: int, first: str, scheme: str, secure, out: list) -> list[str]:  # noqa: ANN001
    """n `graphmpc router` processes (the first on `first`, each further one on a free port,
    joined to every one before it), appended to `out` as they start; their endpoints."""
    from service.processes import Proc, endpoint, free_port

    routes: list[str] = []
    for i in range(n):
        here = first if i == 0 else endpoint(free_port(), scheme)
        cmd = ["router", "--listen", here, *[a for r in routes for a in ("--connect", r)]]
        if secure:
            cmd += ["--secure", str(secure)]
        proc = Proc(cmd, stderr=None)
        out.append(proc)
        proc.wait_line("ready", 60.0)
        routes.append(here)
    return routes


def _delivered(hoods: list, names: list[str], sent: dict) -> Callable[[float], bool]:
    """Whether every plan the vehicles put at plan time t is believed by every neighbour that
    listens for it."""

    def check(t: float) -> bool:
        key_t = round(t, 6)
        for hood, own in hoods:
            believed = hood.plans()
            for other in names:
                if other == own or not hood.matches(other) or (other, key_t) not in sent:
                    continue
                plan = believed.get(other)
                if plan is None or plan.t < t - 1e-9:  # (a refused plan: the wait times out)
                    return False
        return True

    return check


def _always(t: float) -> bool:
    return True


def _started_at(path: str, names: list[str], stop) -> float | None:  # noqa: ANN001
    """A worker's start: PATH.<name>.ready for each of its vehicles, then wait until PATH
    exists; it holds the fleet's time 0 on CLOCK_MONOTONIC (one clock on one machine), which
    every worker's rounds are then aligned on. None: it did not come in time (or `stop`)."""
    from service.commands.run import START_WAIT_S

    for name in names:
        Path(f"{path}.{name}.ready").touch()
    end = time.monotonic() + START_WAIT_S
    while not Path(path).exists():
        if stop.wait(0.005) or time.monotonic() > end:
            return None
    try:  # the fleet's own file, in its own temporary directory: a number, or no start
        origin = float(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return origin if math.isfinite(origin) else None


def _fly(  # noqa: ANN001
    vehicles, record, goals, rate, speed, duration, stop, status_line, delivered,
    origin: float | None = None, traces: dict | None = None,
) -> int:  # fmt: skip
    """Tick every vehicle each period (of simulated time, `speed` times faster than the wall)
    until `duration` simulated seconds or Ctrl-C; a round that overruns its period slows the
    simulation (counted late), as the in-process vehicle does alone. Faster than real time, a
    round also waits, up to one control period of wall time from its start, until every plan
    of the round has reached its neighbours (`delivered`): so `--speed` does not multiply the
    network's delay in simulated time (a 100 ms stall of Zenoh under load is 0.6 s at 6x, and
    a plan that old misleads: measured 0.562 m against 0.72-0.76 m). At real time the round
    never waits beyond its period either way; rounds not delivered in time are counted.
    `origin`: the fleet's time 0 on CLOCK_MONOTONIC (a worker of --processes waits for it, so
    every worker's round k starts at origin + k periods); `traces`: each vehicle's, sampled
    every round."""
    period = 1.0 / rate
    wall = period / speed
    line = status_line(sys.stdout)
    if origin is not None and origin > time.monotonic():
        stop.wait(origin - time.monotonic())
    start = time.monotonic() if origin is None else origin
    next_t = start
    try:
        while not stop.is_set():
            round_start, t_round = time.monotonic(), vehicles[0].sim_time
            for v in vehicles:
                t0 = time.perf_counter()
                v.tick()
                record.tick_ms.append((time.perf_counter() - t0) * 1e3)
            record.ticks += 1
            while not delivered(t_round):
                if time.monotonic() - round_start >= period:
                    record.undelivered += 1
                    break
                time.sleep(0.0005)
            positions = []
            for v in vehicles:
                with v.lock:
                    p = v.plant.position()
                positions.append(None if p is None else np.asarray(p, dtype=float))
            record.observe(vehicles[0].sim_time, positions, goals)
            for v, p in zip(vehicles, positions, strict=True):
                if traces and p is not None:
                    traces[v.instance].sample(v.sim_time, {"p": p}, v.status)
            record.wall_s = time.monotonic() - start
            line.show(_status(vehicles, record), {"mode": "FLEET"}, time.monotonic() - start)
            if duration is not None and vehicles[0].sim_time >= duration - 1e-9:
                break
            next_t += wall
            now = time.monotonic()
            if now > next_t:
                record.late += 1
                next_t = now
            elif stop.wait(next_t - now):
                break
    except KeyboardInterrupt:
        pass
    return 0


@dataclass
class _FleetStatus:
    """The fields StatusLine.format reads, for the whole fleet."""

    state: str
    tick_hz: float
    solve_ms: float
    tracking_error_m: float | None
    clearance_m: float | None
    failsafe: str | None = None


def _status(vehicles, record: FleetRecord) -> _FleetStatus:  # noqa: ANN001
    errs = [e for e in record.goal_error_m.values() if e is not None]
    ms = record.tick_ms[-len(vehicles) :]
    return _FleetStatus(
        state="fleet",
        tick_hz=vehicles[0].status.tick_hz,
        solve_ms=max(ms) if ms else 0.0,
        tracking_error_m=max(errs) if errs else None,
        clearance_m=record.min_distance_m if np.isfinite(record.min_distance_m) else None,
    )
