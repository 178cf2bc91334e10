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
import multiprocessing as mp
import os
import sys
import threading
from collections.abc import Sequence

from bench.soak import Traffic, finish, latency_summary, query_client, start, traffic_parser
from service.processes import Proc, endpoint, free_port


def _client(traffic: Traffic, duration: float, ready, go, results) -> None:
    # a process of its own: its JSON work and GIL do not queue behind the other clients'
    from bench.soak import open_client

    open_client(traffic.connect).close()  # zenoh loaded, the router reachable before the start
    ready.put(traffic.instance)
    go.wait()
    stop = threading.Event()
    threading.Timer(duration, stop.set).start()
    out: dict = {}
    query_client(traffic, stop, out)
    out["instance"] = traffic.instance
    results.put(out)


def phase(
    connect: str, instances: list[str], x0: dict, args: argparse.Namespace, duration: float
) -> dict:
    ctx = mp.get_context("spawn")
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    traffic = [Traffic(connect, inst, x0, args.rate, args.timeout) for inst in instances]
    procs = [
        ctx.Process(target=_client, args=(t, duration, ready, go, results), daemon=True)
        for t in traffic
    ]
    for p in procs:
        p.start()
    try:
        for _ in procs:
            ready.get(timeout=120)
        go.set()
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
        router = start(["router", "--listen", connect])
        procs.append(router)
        router.wait_line("ready", 120.0)
        for name in names:
            serve = [
                "serve", str(args.problem), "--instance", name, "--mode", "client",
                "--connect", connect, "--log", "warning",
            ]  # fmt: skip
            procs.append(start(serve))
        for p in procs[1:]:
            p.wait_line("ready", 120.0)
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
    p = traffic_parser(__doc__, 60.0, "s of the loaded phase", 100.0)
    p.add_argument("--baseline-duration", type=float, help="s of one client alone (default same)")
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--instances", type=int, default=4, help="serve processes, one instance each")
    args = p.parse_args(argv)
    if args.clients < 1 or args.instances < 1:
        p.error("--clients and --instances must be >= 1")
    report = run(args)
    return finish(report, print_report, args.json, report["all_processes_alive_at_end"])


if __name__ == "__main__":
    sys.exit(main())
