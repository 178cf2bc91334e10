"""Round trip of a solve over Zenoh vs the solve time inside the service.

    python -m bench.zenoh_roundtrip [problems/circle.yaml] [--n 300] [--clients 1 4] [--json F]

Starts `graphmpc serve` as a subprocess on a free loopback port, then runs `clients` client
processes (spawned, each with its own Zenoh session) that each send `n` solve queries in an MPC
loop (x0 fixed, t advancing by dt, so the warm start shifts as in operation). For every reply:

    overhead = round trip measured by the client - solve_ms reported by the solver

i.e. Zenoh transport both ways, JSON encode/decode on both sides, the hand-off to the
instance's worker thread, and (with several clients) the wait behind other clients' solves,
which the service serialises per instance by design. Goal: median overhead < 0.5 ms, 1 client.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from service.processes import Proc, endpoint, free_port

WARMUP = 20


def _percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    if not s:
        return float("nan")
    i = min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))
    return s[i]


def _stats(xs: list[float]) -> dict[str, float]:
    return {
        "median": statistics.median(xs) if xs else float("nan"),
        "p99": _percentile(xs, 99),
        "mean": statistics.fmean(xs) if xs else float("nan"),
    }


def _worker(ep: str, k: str, state: dict, dt: float, n: int, start, out, spin_ms=None) -> None:
    """One client process: WARMUP + n queries on k; puts (rtt_ms, inner_ms, errors, bytes).

    inner_ms is the reply's solve_ms, or spin_ms for the echo floor.
    """
    import zenoh

    from schemas.keys import JSON
    from schemas.session import open_session, zenoh_config

    session = open_session(zenoh_config(mode="client", connect=[ep]))
    rtt, inner, errors, size = [], [], 0, 0
    try:
        start.wait()
        for i in range(WARMUP + n):
            body = json.dumps({"state": state, "t": i * dt}).encode()
            t0 = time.perf_counter()
            reply = None
            for r in session.get(
                k,
                payload=body,
                encoding=JSON,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=30,
            ):
                reply = r
                break
            t1 = time.perf_counter()
            if reply is None or reply.ok is None:
                errors += 1
                continue
            data = reply.ok.payload.to_bytes()
            size = len(data)
            ms = spin_ms if spin_ms is not None else json.loads(data)["solve_ms"]
            if i >= WARMUP:
                rtt.append((t1 - t0) * 1e3)
                inner.append(ms)
    finally:
        session.close()
    out.put((rtt, inner, errors, size))


def _echo(ep: str, size: int, spin_ms: float, ready, stop) -> None:
    """The floor: a queryable shaped like the service's (callback -> worker thread -> reply) that
    busy-waits spin_ms, as a solve keeps a core busy, then replies size bytes. No JSON, no
    pydantic, no solver: what Zenoh and two Python processes cost on this machine."""
    import queue
    import threading

    from schemas.session import open_session, zenoh_config

    session = open_session(zenoh_config(mode="peer", listen=[ep]))
    payload = b"x" * size
    todo: queue.Queue = queue.Queue()

    def work() -> None:
        while (query := todo.get()) is not None:
            with query:
                end = time.perf_counter() + spin_ms / 1e3
                while time.perf_counter() < end:
                    pass
                query.reply(ECHO_KEY, payload)

    threading.Thread(target=work, daemon=True).start()
    session.declare_queryable(ECHO_KEY, todo.put)
    ready.set()
    stop.wait()
    todo.put(None)
    session.close()


ECHO_KEY = "graphmpc-bench/echo"


def _clients(ctx, k: str, ep: str, state: dict, dt: float, n: int, clients: int, spin_ms=None):
    start, out = ctx.Event(), ctx.Queue()
    args = (ep, k, state, dt, n, start, out, spin_ms)
    workers = [ctx.Process(target=_worker, args=args) for _ in range(clients)]
    for w in workers:
        w.start()
    time.sleep(1.0)  # every worker has opened its session before the clock starts
    t0 = time.perf_counter()
    start.set()
    results = [out.get(timeout=600) for _ in workers]
    wall = time.perf_counter() - t0
    for w in workers:
        w.join(30)
    return results, wall


def _start_service(problem_path: Path, ep: str) -> Proc:
    # stderr stays this process's: the service's warnings show on the terminal as they come
    proc = Proc(["serve", str(problem_path), "--listen", ep, "--log", "warning"], stderr=None)
    try:
        proc.wait_line("ready", 120.0)  # printed once the alive token is declared
    except Exception:
        proc.stop()
        raise
    return proc


def run(problem_path: str | Path, n: int = 300, clients: int = 1) -> dict[str, Any]:
    """Serve problem_path in a subprocess; `clients` processes x n solves; overhead statistics.

    Returns {"clients", "n", "errors", "rtt_ms", "solve_ms", "overhead_ms", "throughput_hz",
    "reply_bytes"} with median/p99/mean for each *_ms; with one client also "floor_ms": the
    overhead of a bare Zenoh echo with the same reply size and busy time (see _echo).
    """
    from schemas.keys import SOLVE, key
    from schemas.load import load_problem

    problem_path = Path(problem_path)
    problem = load_problem(problem_path)
    state, dt = problem.initial_state, problem.horizon.dt
    ep = endpoint(free_port())
    ctx = mp.get_context("spawn")  # zenoh sessions do not survive fork
    service = _start_service(problem_path, ep)
    try:
        results, wall = _clients(ctx, key(problem.name, SOLVE), ep, state, dt, n, clients)
    finally:
        service.stop()
    rtt = [x for r in results for x in r[0]]
    solve = [x for r in results for x in r[1]]
    overhead = [a - b for r in results for a, b in zip(r[0], r[1], strict=True)]
    out = {
        "problem": problem.name,
        "clients": clients,
        "n": len(rtt),
        "errors": sum(r[2] for r in results),
        "reply_bytes": max(r[3] for r in results),
        "rtt_ms": _stats(rtt),
        "solve_ms": _stats(solve),
        "overhead_ms": _stats(overhead),
        "throughput_hz": (len(rtt) + WARMUP * clients) / wall if wall > 0 else float("nan"),
    }
    if clients == 1 and solve:
        out["floor_ms"] = _floor(ctx, n, out["reply_bytes"], statistics.median(solve))
    return out


def _floor(ctx, n: int, size: int, spin_ms: float) -> dict[str, float]:
    ep = endpoint(free_port())
    ready, stop = ctx.Event(), ctx.Event()
    echo = ctx.Process(target=_echo, args=(ep, size, spin_ms, ready, stop))
    echo.start()
    try:
        ready.wait(60)
        results, _ = _clients(ctx, ECHO_KEY, ep, {}, 0.0, n, 1, spin_ms=spin_ms)
    finally:
        stop.set()
        echo.join(15)
        if echo.is_alive():
            echo.kill()
    return _stats([a - b for a, b in zip(results[0][0], results[0][1], strict=True)])


def _print(result: dict[str, Any]) -> None:
    o, r, s = result["overhead_ms"], result["rtt_ms"], result["solve_ms"]
    print(
        f"{result['clients']} client(s), {result['n']} solves: "
        f"overhead median {o['median']:.3f} ms p99 {o['p99']:.3f} ms | "
        f"round trip median {r['median']:.3f} p99 {r['p99']:.3f} | "
        f"solve median {s['median']:.3f} p99 {s['p99']:.3f} | "
        f"{result['throughput_hz']:.0f} solves/s, {result['errors']} errors"
    )
    if "floor_ms" in result:
        f = result["floor_ms"]
        print(
            f"  floor (bare zenoh echo, {result['reply_bytes']} B reply, same busy time): "
            f"overhead median {f['median']:.3f} ms p99 {f['p99']:.3f} ms"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("problem", nargs="?", default="problems/circle.yaml")
    p.add_argument("--n", type=int, default=300, help="solves per client")
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4])
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    results = []
    for c in args.clients:
        results.append(run(args.problem, args.n, c))
        _print(results[-1])
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
