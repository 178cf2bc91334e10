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
import time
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
    from service.processes import python_cli

    cmd = [*python_cli(), "run", *files, "--no-dashboard", "--rate", f"{rate:g}"]
    for route in routes:
        cmd += ["--join", route]
    cmd += ["--traces", str(traces), "--start-file", str(start)]
    if args.duration is not None:
        cmd += ["--duration", f"{args.duration:g}"]
    if args.secure:
        cmd += ["--secure", args.secure]
    if args.no_neighbours:
        cmd.append("--no-neighbours")
    if args.wind is not None:
        cmd += ["--wind", *map(str, args.wind)]
    if args.noise:
        cmd += ["--noise", f"{args.noise:g}"]
    return cmd


def fly_workers(
    args: Any, files: list[str], problems: list[Problem], rate: float, first: str
) -> int:
    """Start the routers and K workers, start them together, wait for them all, then measure
    the fleet from their traces and report it as the one-process fleet does."""
    from service.commands.run import _start_dashboard
    from service.fleet.mavlink import _read, _wait, latencies, measure
    from service.fleet.run import _start_routers, report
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
            for g in range(k):
                cmd = worker_command(args, files[g::k], routes, Path(tmp), start, rate)
                with open(logs[g], "w") as log:
                    procs.append(
                        subprocess.Popen(
                            cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
                        )
                    )
            if not args.no_dashboard:
                dash = _start_dashboard(first, names[0], args.dashboard_port, args.secure)
            code = _start(procs, start, names)
            if code == 0:
                code = _wait(procs, args.duration)
        finally:
            for proc in procs:
                if proc.poll() is None:
                    stop_process(proc, timeout=30.0)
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
    hoods = latencies(names, counts)
    tallies = {n: c["solves"] for n, c in zip(names, counts, strict=True)}
    failsafes = {n: c["failsafe_periods"] for n, c in zip(names, counts, strict=True)}
    clipped = {n: c["clipped"] for n, c in zip(names, counts, strict=True)}
    report(args.summary, record, hoods, tallies, failsafes, clipped, "failsafe (held) ticks")
    return code


def _start(procs: list[subprocess.Popen], start: Path, names: list[str]) -> int:
    """Once every vehicle is up (its `.ready` file), write time 0 (CLOCK_MONOTONIC, a moment
    ahead) into `start`, atomically: every worker's rounds are aligned on it."""
    from service.commands.run import START_WAIT_S

    end = time.monotonic() + START_WAIT_S
    ready = [Path(f"{start}.{n}.ready") for n in names]
    while not all(r.exists() for r in ready):
        if any(p.poll() is not None for p in procs) or time.monotonic() > end:
            print("graphmpc run: a worker did not come up; stopping the fleet", flush=True)
            return 1
        time.sleep(0.01)
    tmp = start.with_name(start.name + ".tmp")
    tmp.write_text(f"{time.monotonic() + START_AHEAD_S!r}")
    tmp.replace(start)
    return 0
