"""`graphmpc run A.yaml B.yaml ... --processes K`: the in-process fleet spread over K worker
processes, a core's worth of vehicles each.

One process ticks all its vehicles in turn on one core (its interpreter lock): sixteen rovers
took 40 s of wall time for 20 s (tick median 9.9 ms, Dec 21), where two processes of eight, side
by side, kept real time within 5 % (21.0 and 21.8 s). So the vehicles go to K workers in turn
(vehicle i to worker i mod K), each `graphmpc run FILES --join ROUTER --traces DIR --start-file
F`: its vehicles and services as the one-process fleet has them, their services clients of the
run's router(s) (`graphmpc router`, as `--routers` starts them), which carry every plan between
the workers as between machines.

The workers start together: each writes `F.<instance>.ready` per vehicle once its services are
up, and the fleet writes F, holding time 0 on CLOCK_MONOTONIC a moment ahead, once all are:
every worker's round k then starts at that origin plus k periods (one clock on one machine), so
their plan times agree, as a neighbour's plan is read on its own t. Each writes one trace per
vehicle (service/fleet/trace.py), and the fleet is measured from them as `--mavlink`'s is
(service/fleet/mavlink.py): true positions on one grid of plan time, solves by status, plan
latencies across the processes on the machine's clock."""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from schemas.problem import Problem

START_AHEAD_S = 0.5  # time 0 this far after the last worker is ready: each sees the file first


def refusal(vehicles: int, processes: int, speed: float, mavlink: bool) -> str | None:
    """Why this fleet cannot be spread over `processes` workers (None: it can)."""
    if mavlink:
        return "--processes is for in-process vehicles (--mavlink runs a process per vehicle)"
    if not 2 <= processes <= vehicles:
        return f"--processes must be 2 to the number of vehicles ({vehicles}), or 1"
    if speed != 1.0:
        return "--processes flies in real time: --speed must be 1"
    return None


def worker_command(
    args: Any, files: list[str], routes: list[str], traces: Path, start: Path, rate: float
) -> list[str]:
    """The `graphmpc run` of one worker: its vehicles' files, clients of `routes`."""
    from service.fleet.mavlink import run_flags
    from service.processes import python_cli

    cmd = [*python_cli(), "run", *files, "--no-dashboard", "--rate", f"{rate:g}"]
    for route in routes:
        cmd += ["--join", route]
    cmd += ["--traces", str(traces), "--start-file", str(start), *run_flags(args)]
    if args.noise:
        cmd += ["--noise", f"{args.noise:g}"]
    return cmd


def fly_workers(
    args: Any, files: list[str], problems: list[Problem], rate: float, first: str
) -> int:
    """Start the routers and K workers, start them together, wait for them all, then measure
    the fleet from their traces and report it as the one-process fleet does."""
    from service.commands.run import START_WAIT_S, _start_dashboard
    from service.fleet.mavlink import (
        _read,
        _wait,
        launch,
        measure,
        report_traces,
        start_together,
        stop_all,
    )
    from service.fleet.run import _start_routers
    from service.processes import stop_process

    k = args.processes
    names = [p.name for p in problems]
    scheme = "tls" if args.secure else "tcp"
    hear = "hearing each other" if not args.no_neighbours else "NOT hearing each other"
    routers: list[Any] = []
    procs: list[subprocess.Popen] = []
    dash = None
    with tempfile.TemporaryDirectory(prefix="graphmpc-fleet-") as tmp:
        start = Path(tmp) / "start"
        logs = [Path(tmp) / f"worker{g}.log" for g in range(k)]
        code = 0
        try:
            routes = _start_routers(max(args.routers, 1), first, scheme, args.secure, routers)
            print(
                f"graphmpc run: fleet of {len(files)} in-process vehicles over {k} processes "
                f"({', '.join(names)}), {hear}, at {rate:g} Hz; {len(routes)} router(s), the "
                f"first on {first}",
                flush=True,
            )
            cmds = [
                worker_command(args, files[g::k], routes, Path(tmp), start, rate) for g in range(k)
            ]
            launch(cmds, logs, procs)
            if not args.no_dashboard:
                dash = _start_dashboard(first, names[0], args.dashboard_port, args.secure)
            code = start_together(procs, start, names, START_WAIT_S, ahead=START_AHEAD_S)
            if code == 0:
                code = _wait(procs, args.duration)
        finally:
            stop_all(procs)
            if dash is not None:
                stop_process(dash)
            for router in reversed(routers):
                router.stop()
        traces = [Path(tmp) / f"{n}.trace" for n in names]
        failed = [
            (g, p.returncode, logs[g])
            for g, p in enumerate(procs)
            if p.returncode != 0 or not all(t.is_file() for t in traces[g::k])
        ]
        for g, rc, log in failed:
            tail = log.read_text()[-2000:] if log.is_file() else ""
            print(f"graphmpc run: worker {g} ended {rc}:\n{tail}", file=sys.stderr)
        if failed or code != 0:
            return 1
        read = [_read(t) for t in traces]
    record = measure(problems, read, rate)
    counts = [c for _, c in read]
    record.late = max(int(c.get("late_rounds", 0)) for c in counts)  # the slowest worker's
    record.wall_s = max(float(c.get("wall_s", 0.0)) for c in counts)
    # each vehicle's whole tick (solve, plant step, publish), not only its solve (measure's)
    record.tick_ms = [ms for c in counts for ms in c.get("tick_ms", [])]
    report_traces(args.summary, names, counts, record, "failsafe (held) ticks")
    return code
