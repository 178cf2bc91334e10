"""Load: several clients against several services joined by a router; reply p99 under load
against one client alone, and lost replies.

A `graphmpc router` on loopback, --instances `graphmpc serve` processes (one instance each,
v0..v<n-1>, in client mode through the router), then two phases of solve queries at --rate Hz
per client, each client its own process and Zenoh session:
1. one client against v0 (the baseline p99);
2. --clients clients at once, client i against v<i mod n>.
A query with no reply within --timeout is lost; `busy` and other ErrorReplies are counted.

    python -m bench.load --duration 60 --clients 8 --instances 4 --rate 100 --json load.json

Stops by itself; stops every process it started, by PID.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from bench.soak import CIRCLE, Proc, endpoint, free_port, latency_summary, query_client


def _client(
    connect: str,
    instance: str,
    x0: dict,
    rate: float,
    timeout: float,
    duration: float,
    ready,
    start,
    results,
) -> None:
    # a process of its own: its JSON work and GIL do not queue behind the other clients'
    from bench.soak import open_client

    open_client(connect).close()  # zenoh loaded and the router reachable before the start
    ready.put(instance)
    start.wait()
    stop = threading.Event()
    threading.Timer(duration, stop.set).start()
    out: dict = {}
    query_client(connect, instance, x0, rate, timeout, stop, out)
    out["instance"] = instance
    results.put(out)


def phase(
    connect: str, instances: list[str], x0: dict, args: argparse.Namespace, duration: float
) -> dict:
    ctx = mp.get_context("spawn")
    ready, results, start = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs = [
        ctx.Process(
            target=_client,
            args=(connect, inst, x0, args.rate, args.timeout, duration, ready, start, results),
            daemon=True,
        )
        for inst in instances
    ]
    for p in procs:
        p.start()
    try:
        for _ in procs:
            ready.get(timeout=120)
        start.set()
        outs = [results.get(timeout=duration + args.timeout + 120) for _ in procs]
    finally:
        for p in procs:  # ours, by PID: each has returned its result and exits
            p.join(10)
            if p.is_alive():
                p.terminate()
                p.join(5)
    ms = [x for o in outs for x in o["latencies_ms"]]
    codes: dict[str, int] = {}
    for o in outs:
        for c, n in o["error_codes"].items():
            codes[c] = codes.get(c, 0) + n
    return {
        "clients": len(instances),
        "sent": sum(o["sent"] for o in outs),
        "lost": sum(o["lost"] for o in outs),
        "errors": sum(o["errors"] for o in outs),
        "error_codes": codes,
        "replies_per_s": len(ms) / duration,
        **latency_summary(ms),
        "per_client_p99_ms": [latency_summary(o["latencies_ms"])["p99_ms"] for o in outs],
    }


def run(args: argparse.Namespace) -> dict:
    from schemas.load import load_problem

    problem = load_problem(args.problem)
    x0 = {k: list(v) for k, v in problem.initial_state.items()}
    connect = endpoint(free_port())
    names = [f"v{i}" for i in range(args.instances)]
    procs: list[Proc] = []
    try:
        router = Proc(["router", "--listen", connect])
        procs.append(router)
        router.wait_for("ready")
        for name in names:
            serve = [
                "serve", str(args.problem), "--instance", name, "--mode", "client",
                "--connect", connect, "--log", "warning",
            ]  # fmt: skip
            procs.append(Proc(serve))
        for p in procs[1:]:
            p.wait_for("ready")
        base_s = args.baseline_duration or args.duration
        baseline = phase(connect, names[:1], x0, args, base_s)
        loaded = phase(
            connect, [names[i % len(names)] for i in range(args.clients)], x0, args, args.duration
        )
        alive = all(p.alive() for p in procs)
    finally:
        for p in reversed(procs):
            p.stop()
    ratio = (
        loaded["p99_ms"] / baseline["p99_ms"] if loaded["p99_ms"] and baseline["p99_ms"] else None
    )
    return {
        "problem": str(args.problem),
        "instances": args.instances,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "baseline": baseline,
        "loaded": loaded,
        "p99_ratio": ratio,
        "all_processes_alive_at_end": alive,
        "load_average": os.getloadavg(),
        "cpus": os.cpu_count(),
    }


def print_report(r: dict) -> None:
    fmt = lambda x: "-" if x is None else f"{x:.1f}"  # noqa: E731
    lines = [
        f"load: {r['instances']} services behind a router, {r['rate_hz']:g} Hz per client, "
        f"{r['duration_s']:g} s per phase ({r['cpus']} CPUs, load average "
        f"{', '.join(f'{x:.2f}' for x in r['load_average'])})"
    ]
    for name in ("baseline", "loaded"):
        ph = r[name]
        lines.append(
            f"  {name}: {ph['clients']} client(s), {ph['sent']} sent, "
            f"{ph['replies_per_s']:.0f} replies/s, p50 {fmt(ph['p50_ms'])} ms, "
            f"p99 {fmt(ph['p99_ms'])} ms, max {fmt(ph['max_ms'])} ms, lost {ph['lost']}, "
            f"errors {ph['errors']} {ph['error_codes'] or ''}"
        )
    lines.append(
        f"  p99 loaded / one client: {fmt(r['p99_ratio'])}x; every process alive at the end: "
        f"{r['all_processes_alive_at_end']}"
    )
    print("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--problem", type=Path, default=CIRCLE)
    p.add_argument("--duration", type=float, default=60.0, help="s of the loaded phase")
    p.add_argument("--baseline-duration", type=float, help="s of one client alone (default same)")
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--instances", type=int, default=4, help="serve processes, one instance each")
    p.add_argument("--rate", type=float, default=100.0, help="Hz per client (default 100)")
    p.add_argument("--timeout", type=float, default=2.0, help="s before a reply counts as lost")
    p.add_argument("--json", type=Path, help="write the report here")
    args = p.parse_args(argv)
    if args.clients < 1 or args.instances < 1:
        p.error("--clients and --instances must be >= 1")
    report = run(args)
    print_report(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["all_processes_alive_at_end"] else 1


if __name__ == "__main__":
    sys.exit(main())
