"""`graphmpc run A.yaml B.yaml ... --mavlink`: the fleet flown as `graphmpc run` flies one
vehicle over MAVLink, one process per vehicle: `graphmpc run FILE` with its own MAVLink
simulator (the ground vehicle or the quadrotor, service/sim), its own MAVSDK bridge in offboard
and its own service, as on the vehicle's own computer.

The services mesh over Zenoh (each listens on its own endpoint, the first on the run's, and
connects to every one before it), so each hears the others' plans through `neighbours:`. The
bridges' plan clocks share one time 0 through a file (`--clock-file`, service/bridge/clock.py:
the first bridge in offboard writes it), because a neighbour's plan is read on its own t. Each
vehicle writes its simulator's true position every control period, and its counts, to a trace
(`--trace`, service/fleet/trace.py); the fleet is measured from those, on one time grid.

One process per vehicle, not threads in one: four simulators, bridges and services in one
Python process starved each other of the GIL (solve median 10-18 ms against 3.7 ms with two,
bridges holding on stale telemetry; docs/fleet.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from schemas.problem import Problem
from service.fleet.run import FleetRecord, contact_distance, goal_of, plan_latencies, report

START_S = 60.0  # beyond --duration: connecting, arming, landing and the kernels' first load


def refusal(problems: list[Problem], speed: float, routers: int) -> str | None:
    """Why these problems cannot fly as a fleet over MAVLink (None: they can)."""
    from service.commands.run import _flies_over_mavlink

    if speed != 1.0:
        return "--mavlink flies in real time: --speed must be 1"
    if routers:
        return "--mavlink: the vehicles' services mesh as peers (--routers is for in-process)"
    off = [p.name for p in problems if not _flies_over_mavlink(p)]
    if off:
        return (
            f"--mavlink: {', '.join(off)} cannot fly through the bridge (no px4 mapping the "
            "MAVLink simulator flies; docs/px4.md): run the fleet without --mavlink"
        )
    return None


def vehicle_command(
    args: Any, file: str, listen: str, peers: list[str], clock: Path, trace: Path, rate: float
) -> list[str]:
    """The `graphmpc run` of one vehicle of the fleet."""
    from service.commands.bridge_flags import policy_argv
    from service.processes import python_cli

    cmd = [*python_cli(), "run", file, "--no-dashboard", "--listen", listen, *policy_argv(args)]
    for peer in peers:
        cmd += ["--connect", peer]
    cmd += ["--clock-file", str(clock), "--trace", str(trace), "--rate", f"{rate:g}"]
    cmd += ["--start-file", f"{clock}.start"]
    return cmd + run_flags(args)


def run_flags(args: Any) -> list[str]:
    """The flags every process of a fleet takes from the fleet's own run (--mavlink's
    vehicles, --processes' workers)."""
    cmd = [] if args.duration is None else ["--duration", f"{args.duration:g}"]
    if args.secure:
        cmd += ["--secure", args.secure]
    if args.no_neighbours:
        cmd.append("--no-neighbours")
    if args.wind is not None:
        cmd += ["--wind", *map(str, args.wind)]
    return cmd


def launch(cmds: list[list[str]], logs: list[Path], procs: list[subprocess.Popen]) -> None:
    """One process per command, its output to its log, each in a session of its own, appended
    to `procs` as it starts (a failed start leaves the ones before it there to be stopped)."""
    for cmd, path in zip(cmds, logs, strict=True):
        with open(path, "w") as log:
            procs.append(
                subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            )


def stop_all(procs: list[subprocess.Popen]) -> None:
    """Every process still running (Ctrl-C, a limit): SIGTERM, so a vehicle lands and ends."""
    from service.processes import stop_process

    for proc in procs:
        if proc.poll() is None:
            stop_process(proc, timeout=30.0)


def fly_processes(
    args: Any, files: list[str], problems: list[Problem], rate: float, first: str
) -> int:
    """Start a `graphmpc run` per vehicle, wait for them all (Ctrl-C / SIGTERM: they land
    and stop), then measure the fleet from their traces and report it as the in-process
    fleet does."""
    from service.commands.run import _start_dashboard
    from service.processes import endpoint, free_port, stop_process

    scheme = "tls" if args.secure else "tcp"
    names = [p.name for p in problems]
    hear = "hearing each other" if not args.no_neighbours else "NOT hearing each other"
    procs: list[subprocess.Popen] = []
    dash = None
    with tempfile.TemporaryDirectory(prefix="graphmpc-fleet-") as tmp:
        clock = Path(tmp) / "clock"
        traces = [Path(tmp) / f"{i}.trace" for i in range(len(files))]
        logs = [Path(tmp) / f"{i}.log" for i in range(len(files))]
        endpoints = [first] + [endpoint(free_port(), scheme) for _ in files[1:]]
        print(
            f"graphmpc run: fleet of {len(files)} vehicles over MAVLink, a process each (its "
            f"simulator, MAVSDK bridge and service: {', '.join(names)}), {hear}, at {rate:g} Hz; "
            f"first service on {first}",
            flush=True,
        )
        code = 0
        try:
            cmds = [
                vehicle_command(args, f, endpoints[i], endpoints[:i], clock, traces[i], rate)
                for i, f in enumerate(files)
            ]
            launch(cmds, logs, procs)
            if not args.no_dashboard:
                dash = _start_dashboard(first, names[0], args.dashboard_port, args.secure)
            code = start_together(procs, Path(f"{clock}.start"), names, START_S)
            if code == 0:
                code = _wait(procs, args.duration)
        finally:
            stop_all(procs)
            if dash is not None:
                stop_process(dash)
        failed = [
            (n, p.returncode, log)
            for n, p, log in zip(names, procs, logs, strict=True)
            if p.returncode != 0 or not traces[names.index(n)].is_file()
        ]
        for name, rc, log in failed:
            tail = log.read_text()[-2000:] if log.is_file() else ""
            print(f"graphmpc run: vehicle {name} ended {rc}:\n{tail}", file=sys.stderr)
        if failed:
            return 1
        read = [_read(t) for t in traces]
    record = measure(problems, read, rate)
    report_traces(
        args.summary, names, [counts for _, counts in read], record, "failsafe control periods"
    )
    return code


def report_traces(
    path: str | None, names: list[str], counts: list[dict], record: FleetRecord, held: str
) -> None:
    """The fleet's report (service/fleet/run.report) from its vehicles' trace counts."""
    tallies = {n: c["solves"] for n, c in zip(names, counts, strict=True)}
    failsafes = {n: c["failsafe_periods"] for n, c in zip(names, counts, strict=True)}
    clipped = {n: c["clipped"] for n, c in zip(names, counts, strict=True)}
    report(path, record, latencies(names, counts), tallies, failsafes, clipped, held)


def latencies(names: list[str], counts: list[dict]) -> dict[str, dict]:
    """Each vehicle's neighbour counts with the plan latencies across the processes: from a
    plan's put in its publisher's process to its acceptance (delivery) and to the first solve
    that used it (publish_to_use), both on the machine's CLOCK_MONOTONIC."""
    sent = {(n, round(float(t), 6)): float(at) for c in counts for n, t, at in c["sent"]}
    out = {}
    for name, c in zip(names, counts, strict=True):
        if c["neighbours"] is not None:
            heard, used = map(tuple, c["heard"]), map(tuple, c["used"])
            out[name] = c["neighbours"] | plan_latencies(heard, used, sent)
    return out


def start_together(
    procs: list[subprocess.Popen],
    start: Path,
    names: list[str],
    timeout: float,
    ahead: float | None = None,
) -> int:
    """Once every vehicle is up (`<start>.<name>.ready`), create `start`, atomically, so they
    start together: each --mavlink bridge then connects and enters offboard within about a
    second of the others, so the first one's time 0 is everyone's (one process compiling or
    importing slower had a rover start 3 s behind its reference, the others ahead of theirs).
    `ahead`: the file holds time 0 on CLOCK_MONOTONIC, this far from now, on which every
    --processes worker aligns its rounds. 1 if a process ended or `timeout` passed first."""
    end = time.monotonic() + timeout
    ready = [Path(f"{start}.{n}.ready") for n in names]
    while not all(r.exists() for r in ready):
        if any(p.poll() is not None for p in procs) or time.monotonic() > end:
            print("graphmpc run: a vehicle did not come up; stopping the fleet", flush=True)
            return 1
        time.sleep(0.01)
    tmp = start.with_name(start.name + ".tmp")
    tmp.write_text("" if ahead is None else f"{time.monotonic() + ahead!r}")
    tmp.replace(start)
    return 0


def _wait(procs: list[subprocess.Popen], duration: float | None) -> int:
    """Wait for every vehicle's process; 1 if one failed or overran its time."""
    end = None if duration is None else time.monotonic() + duration + START_S
    try:
        while any(p.poll() is None for p in procs):
            if end is not None and time.monotonic() > end:
                print("graphmpc run: a vehicle overran its time; stopping the fleet", flush=True)
                return 1
            time.sleep(0.2)
    except KeyboardInterrupt:
        return 0
    return 0 if all(p.returncode == 0 for p in procs) else 1


def _read(path: Path) -> tuple[list[dict], dict]:
    """A trace's samples and its counts (its last line)."""
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return lines[:-1], lines[-1]["counts"]


def measure(
    problems: list[Problem], traces: list[tuple[list[dict], dict]], rate: float
) -> FleetRecord:
    """The fleet's record on one grid of plan time (every control period, from the first
    sample to the last time every vehicle was sampled): each vehicle's true position there,
    linear between its own samples (each process samples on its own wall clock)."""
    record = FleetRecord([p.name for p in problems], contact_distance(problems))
    goals = [goal_of(p) for p in problems]
    series = []
    for samples, counts in traces:
        t = np.array([s["t"] for s in samples], dtype=float)
        p = np.array([s["p"] for s in samples], dtype=float).reshape(len(samples), -1)
        series.append((t, p))
        record.tick_ms.extend(counts["solve_ms"])
    if any(t.size == 0 for t, _ in series):
        return record  # a vehicle never flew: nothing to measure
    start = max(t[0] for t, _ in series)
    stop = min(t[-1] for t, _ in series)
    for tk in np.arange(start, stop + 1e-9, 1.0 / rate):
        positions = [
            np.array([np.interp(tk, t, p[:, j]) for j in range(p.shape[1])]) for t, p in series
        ]
        record.ticks += 1
        record.observe(float(tk), positions, goals)
    record.wall_s = float(stop - start)
    return record
