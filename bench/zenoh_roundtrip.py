"""Round trip of a solve over Zenoh vs the solve time inside the service, and where it goes.

    python -m bench.zenoh_roundtrip [problems/circle.yaml] [--n 300] [--clients 1 4]
                                    [--detail full plan first_control] [--plan-subscriber]
                                    [--json F]

One client (the default first run): the service runs in a spawned process (`Service`, as
`graphmpc serve` builds it) with its solve queries stage-profiled (service/server/profile.py),
beside a bare Python Zenoh queryable in another process. One client process sends, interleaved,
a solve query at each detail level (x0 fixed, t advancing by dt, so the warm start shifts as in
operation) and after each one a query to the bare queryable, which busy-waits that reply's
solve_ms (a solve keeps a core busy) and answers as many bytes as that reply had, from its
callback ("bare") and from a worker thread as the service does ("bare+worker"). For each:

    overhead = round trip at the client - solve_ms (bare: - the time it busy-waited)
    beyond bare = the service's overhead - the bare queryable's (medians; and per pair)

i.e. what the service adds to Zenoh itself: JSON both ways, validation, the locks around the
solve, the reply's construction and encoding. Issue 26's goals: beyond bare <= 0.2 ms median at
first_control, <= 0.4 ms at full. `--plan-subscriber` adds a process subscribed to the plan
key, as an open dashboard is (the service then publishes a Plan after every reply).

Several clients: `graphmpc serve` in a subprocess and that many client processes, each sending
n full solves; their overhead includes the wait behind each other's solves (one graph per
instance, by design).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from service.processes import Proc, endpoint, free_port

WARMUP = 20
DETAILS = ("full", "plan", "first_control")
BARE_KEY = "graphmpc-bench/bare"
BARE_WORKER_KEY = "graphmpc-bench/bare-worker"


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


def _get(session, k: str, body: bytes):
    """One query; the first reply (no consolidation: as clients/ asks) or None."""
    import zenoh

    from schemas.keys import JSON

    for r in session.get(
        k, payload=body, encoding=JSON, consolidation=zenoh.ConsolidationMode.NONE, timeout=30
    ):
        return r
    return None


# ------------------------------------------------------------------------------ one client


def _serve(problem_path: str, ep: str, ready, stop, out) -> None:
    """The service, as `graphmpc serve FILE --listen ep` builds it, its solves profiled."""
    from schemas.load import parse_problem
    from service.server import Service
    from service.server.profile import StageProfile

    text = Path(problem_path).read_text()
    problem = parse_problem(text, problem_path)
    with Service([(problem.name, problem, text)], listen=[ep]) as svc:
        profile = StageProfile()
        for w in svc._wirings.values():
            w.profile = profile
        ready.set()
        stop.wait()
        out.put(profile.rows)


def _bare(ep: str, ready, stop) -> None:
    """Bare Python Zenoh queryables: payload b"<bytes> <spin ms>" -> busy-wait, then that many
    bytes. BARE_KEY answers in Zenoh's callback; BARE_WORKER_KEY hands the query to a worker
    thread first (a Python hand-off, as the service did before its worker read Zenoh's channel
    itself: issue 26)."""
    import queue
    import threading

    from schemas.session import open_session, zenoh_config

    session = open_session(zenoh_config(mode="peer", listen=[ep]))

    def answer(query) -> None:
        with query:
            size, spin = query.payload.to_bytes().split()
            end = time.perf_counter() + float(spin) / 1e3
            while time.perf_counter() < end:
                pass
            query.reply(query.key_expr, b"x" * int(size))

    todo: queue.Queue = queue.Queue()

    def work() -> None:
        while (query := todo.get()) is not None:
            answer(query)

    threading.Thread(target=work, daemon=True).start()
    session.declare_queryable(BARE_KEY, answer)
    session.declare_queryable(BARE_WORKER_KEY, todo.put)
    ready.set()
    stop.wait()
    todo.put(None)
    session.close()


def _plan_subscriber(ep: str, k: str, ready, stop, out) -> None:
    """An open dashboard's part: subscribed to the instance's plans (counts them)."""
    from schemas.session import open_session, zenoh_config

    session = open_session(zenoh_config(mode="client", connect=[ep]))
    plans = [0]

    def on_plan(sample) -> None:
        plans[0] += 1

    session.declare_subscriber(k, on_plan)
    ready.set()
    stop.wait()
    session.close()
    out.put(plans[0])


def _interleaved(svc_ep, bare_ep, k, state, dt, n, details, start, out) -> None:
    """The one client: per round, each detail's solve query then the two bare ones."""
    from schemas.session import open_session, zenoh_config

    svc = open_session(zenoh_config(mode="client", connect=[svc_ep]))
    bare = open_session(zenoh_config(mode="client", connect=[bare_ep]))
    rows: dict[str, list[tuple[float, float, float, float, int]]] = {d: [] for d in details}
    errors = 0
    try:
        start.wait()
        j = 0
        for i in range(WARMUP + n):
            for d in details:
                req: dict[str, Any] = {"state": state, "t": j * dt}
                if d != "full":  # a full request is today's, byte for byte
                    req["detail"] = d
                j += 1
                body = json.dumps(req).encode()
                t0 = time.perf_counter()
                reply = _get(svc, k, body)
                t1 = time.perf_counter()
                if reply is None or reply.ok is None:
                    errors += 1
                    continue
                data = reply.ok.payload.to_bytes()
                solve_ms = json.loads(data)["solve_ms"]
                echo = b"%d %.6f" % (len(data), solve_ms)
                times = []
                for bk in (BARE_KEY, BARE_WORKER_KEY):
                    b0 = time.perf_counter()
                    r = _get(bare, bk, echo)
                    times.append((time.perf_counter() - b0) * 1e3)
                    if r is None or r.ok is None:
                        errors += 1
                if i >= WARMUP:
                    rows[d].append(((t1 - t0) * 1e3, solve_ms, times[0], times[1], len(data)))
    finally:
        svc.close()
        bare.close()
    out.put((rows, errors))


def _spawned(ctx, target, *args, out=None) -> tuple[Any, Any, Any]:
    """A process target(*args, ready, stop[, out]); (process, ready, stop)."""
    ready, stop = ctx.Event(), ctx.Event()
    tail = (ready, stop) if out is None else (ready, stop, out)
    proc = ctx.Process(target=target, args=(*args, *tail))
    proc.start()
    return proc, ready, stop


def _wait_ready(procs) -> None:
    for proc, ready, _ in procs:
        if not ready.wait(180):
            raise RuntimeError(f"{proc.name} did not start")


def _end(proc, stop) -> None:
    stop.set()
    proc.join(30)
    if proc.is_alive():
        proc.kill()


def run_interleaved(
    problem_path: str | Path,
    n: int = 300,
    details: tuple[str, ...] = DETAILS,
    plan_subscriber: bool = False,
) -> dict[str, Any]:
    """One client, interleaved with the bare queryables (see the module docstring).

    Returns {"problem", "clients": 1, "n", "errors", "load_average", "plans_received",
    "details": {detail: {"reply_bytes", "rtt_ms", "solve_ms", "overhead_ms",
    "bare_overhead_ms", "bare_worker_overhead_ms", "beyond_bare_ms", "paired_beyond_bare_ms"}},
    "profile_ms": {detail: {stage: {median, p99}}}}.
    """
    from schemas.keys import PLAN, SOLVE, key
    from schemas.load import load_problem

    problem_path = Path(problem_path)
    problem = load_problem(problem_path)
    ctx = mp.get_context("spawn")  # zenoh sessions do not survive fork
    svc_ep, bare_ep = endpoint(free_port()), endpoint(free_port())
    profile_q, client_q, plans_q = ctx.Queue(), ctx.Queue(), ctx.Queue()
    procs = []
    try:
        service = _spawned(ctx, _serve, str(problem_path), svc_ep, out=profile_q)
        bare = _spawned(ctx, _bare, bare_ep)
        procs = [service, bare]
        if plan_subscriber:  # it connects to the service: once the service listens
            _wait_ready(procs)
            plan_key = key(problem.name, PLAN)
            procs.append(_spawned(ctx, _plan_subscriber, svc_ep, plan_key, out=plans_q))
        _wait_ready(procs)
        start = ctx.Event()
        args = (svc_ep, bare_ep, key(problem.name, SOLVE), problem.initial_state)
        client = ctx.Process(
            target=_interleaved,
            args=(*args, problem.horizon.dt, n, tuple(details), start, client_q),
        )
        client.start()
        time.sleep(1.0)  # its sessions are open before the clock starts
        load = os.getloadavg()
        start.set()
        rows, errors = client_q.get(timeout=900)
        client.join(30)
    finally:
        for _, _, stop in procs:
            stop.set()
    profile_rows = profile_q.get(timeout=60)
    plans = plans_q.get(timeout=60) if plan_subscriber else None
    for proc, _, stop in procs:
        _end(proc, stop)
    return _interleaved_result(problem.name, n, errors, load, plans, rows, profile_rows)


def _interleaved_result(name, n, errors, load, plans, rows, profile_rows) -> dict[str, Any]:
    from service.server.profile import StageProfile

    out: dict[str, Any] = {
        "problem": name,
        "clients": 1,
        "n": n,
        "errors": errors,
        "load_average": [round(x, 2) for x in load],
        "plans_received": plans,
        "details": {},
    }
    for d, rs in rows.items():
        oh = [r[0] - r[1] for r in rs]
        bare = [r[2] - r[1] for r in rs]
        worker = [r[3] - r[1] for r in rs]
        o, b = _stats(oh), _stats(bare)
        out["details"][d] = {
            "reply_bytes": max((r[4] for r in rs), default=0),
            "rtt_ms": _stats([r[0] for r in rs]),
            "solve_ms": _stats([r[1] for r in rs]),
            "overhead_ms": o,
            "bare_overhead_ms": b,
            "bare_worker_overhead_ms": _stats(worker),
            "beyond_bare_ms": {"median": o["median"] - b["median"], "p99": o["p99"] - b["p99"]},
            "paired_beyond_bare_ms": _stats([a - c for a, c in zip(oh, bare, strict=True)]),
        }
    profile = StageProfile()
    seen: dict[str, int] = {}
    for detail, ms, solve_ms in profile_rows:  # the client's warm-up rounds left out
        seen[detail] = seen.get(detail, 0) + 1
        if seen[detail] > WARMUP:
            profile.rows.append((detail, ms, solve_ms))
    out["profile_ms"] = profile.summary()
    return out


# ------------------------------------------------------------------------- several clients


def _worker(ep: str, k: str, state: dict, dt: float, n: int, start, out) -> None:
    """One of several client processes: WARMUP + n full solves on k."""
    from schemas.session import open_session, zenoh_config

    session = open_session(zenoh_config(mode="client", connect=[ep]))
    rtt, inner, errors, size = [], [], 0, 0
    try:
        start.wait()
        for i in range(WARMUP + n):
            body = json.dumps({"state": state, "t": i * dt}).encode()
            t0 = time.perf_counter()
            reply = _get(session, k, body)
            t1 = time.perf_counter()
            if reply is None or reply.ok is None:
                errors += 1
                continue
            data = reply.ok.payload.to_bytes()
            size = len(data)
            if i >= WARMUP:
                rtt.append((t1 - t0) * 1e3)
                inner.append(json.loads(data)["solve_ms"])
    finally:
        session.close()
    out.put((rtt, inner, errors, size))


def run_concurrent(problem_path: str | Path, n: int, clients: int) -> dict[str, Any]:
    """`graphmpc serve` in a subprocess, `clients` processes x n full solves."""
    from schemas.keys import SOLVE, key
    from schemas.load import load_problem

    problem_path = Path(problem_path)
    problem = load_problem(problem_path)
    ep = endpoint(free_port())
    ctx = mp.get_context("spawn")
    proc = Proc(["serve", str(problem_path), "--listen", ep, "--log", "warning"], stderr=None)
    try:
        proc.wait_line("ready", 120.0)  # printed once the alive token is declared
        start, out = ctx.Event(), ctx.Queue()
        args = (ep, key(problem.name, SOLVE), problem.initial_state, problem.horizon.dt, n)
        workers = [ctx.Process(target=_worker, args=(*args, start, out)) for _ in range(clients)]
        for w in workers:
            w.start()
        time.sleep(1.0)  # every worker has opened its session before the clock starts
        load = os.getloadavg()
        t0 = time.perf_counter()
        start.set()
        results = [out.get(timeout=600) for _ in workers]
        wall = time.perf_counter() - t0
        for w in workers:
            w.join(30)
    finally:
        proc.stop()
    rtt = [x for r in results for x in r[0]]
    overhead = [a - b for r in results for a, b in zip(r[0], r[1], strict=True)]
    return {
        "problem": problem.name,
        "clients": clients,
        "n": len(rtt),
        "errors": sum(r[2] for r in results),
        "load_average": [round(x, 2) for x in load],
        "reply_bytes": max(r[3] for r in results),
        "rtt_ms": _stats(rtt),
        "solve_ms": _stats([x for r in results for x in r[1]]),
        "overhead_ms": _stats(overhead),
        "throughput_hz": (len(rtt) + WARMUP * clients) / wall if wall > 0 else float("nan"),
    }


def run(
    problem_path: str | Path,
    n: int = 300,
    clients: int = 1,
    details: tuple[str, ...] = DETAILS,
    plan_subscriber: bool = False,
) -> dict[str, Any]:
    """One client: run_interleaved (profile and bare comparison); several: run_concurrent."""
    if clients == 1:
        return run_interleaved(problem_path, n, details, plan_subscriber)
    return run_concurrent(problem_path, n, clients)


# ---------------------------------------------------------------------------------- output


def report(result: dict[str, Any]) -> list[str]:
    """The result as the lines `graphmpc bench --zenoh` and this module print."""
    load = " ".join(f"{x:.2f}" for x in result["load_average"])
    if result["clients"] > 1:
        o, r, s = result["overhead_ms"], result["rtt_ms"], result["solve_ms"]
        return [
            f"{result['problem']}: {result['clients']} clients x {result['n'] // result['clients']}"
            f" full solves, {result['reply_bytes']} B replies (load average {load})",
            f"  overhead median {o['median']:.3f} ms p99 {o['p99']:.3f} | round trip median "
            f"{r['median']:.3f} p99 {r['p99']:.3f} | solve median {s['median']:.3f} p99 "
            f"{s['p99']:.3f} | {result['throughput_hz']:.0f} solves/s, {result['errors']} errors",
        ]
    plans = result.get("plans_received")
    sub = "no plan subscriber" if plans is None else f"a plan subscriber ({plans} plans received)"
    lines = [
        f"{result['problem']}: {result['n']} solve queries per detail, interleaved with a bare "
        f"Python queryable answering as many bytes; {sub}; {result['errors']} errors; "
        f"load average {load}",
        "  ms, median / p99       bytes   round trip       solve   overhead      bare    "
        "bare+worker   beyond bare  (paired)",
    ]
    for d, x in result["details"].items():

        def mp_(s: dict[str, float]) -> str:
            return f"{s['median']:.3f}/{s['p99']:.3f}"

        lines.append(
            f"  {d:<20} {x['reply_bytes']:>7}  {mp_(x['rtt_ms']):>13} {mp_(x['solve_ms']):>11} "
            f"{mp_(x['overhead_ms']):>11} {mp_(x['bare_overhead_ms']):>11} "
            f"{mp_(x['bare_worker_overhead_ms']):>11} {mp_(x['beyond_bare_ms']):>13} "
            f"({mp_(x['paired_beyond_bare_ms'])})"
        )
    prof = result["profile_ms"]
    if prof:
        from service.server.profile import STAGES

        stages = (STAGES[0], "solve_ms", "solve_rest", *STAGES[2:], "in_service")
        lines.append(
            "  inside the service, ms median / p99 (in_service: decode to finalise - solve_ms)"
        )
        lines.append("  " + f"{'stage':<12}" + "".join(f"{d:>20}" for d in prof))
        for stage in stages:
            cells = []
            for d in prof:
                s = prof[d].get(stage)
                cells.append(f"{s['median']:.3f}/{s['p99']:.3f}" if s else "-")
            lines.append("  " + f"{stage:<12}" + "".join(f"{c:>20}" for c in cells))
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("problem", nargs="?", default="problems/circle.yaml")
    p.add_argument("--n", type=int, default=300, help="solves per client (and per detail)")
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4])
    p.add_argument("--detail", nargs="+", choices=DETAILS, default=list(DETAILS))
    p.add_argument("--plan-subscriber", action="store_true", help="as an open dashboard")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    results = []
    for c in args.clients:
        results.append(run(args.problem, args.n, c, tuple(args.detail), args.plan_subscriber))
        print("\n".join(report(results[-1])), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
