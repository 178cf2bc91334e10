"""Soak: one `graphmpc serve` for a long time under steady traffic; RSS growth, reply
latency and lost replies.

Traffic, all over loopback at --rate Hz each:
- a query client: a SolveRequest on `…/solve` per tick, waits for its reply (lost: none within
  --timeout);
- a streaming client: a StateUpdate on `…/state` per tick, its plan awaited on `…/plan` (a put
  whose seq never gets a plan of that seq or newer is lost; one overtaken by a newer put is
  superseded, which the service's newest-wins mailbox does by design);
- a dashboard-like subscriber: decodes every Plan on `…/plan` and reads the problem once, as
  web/feed.py does (or, with --dashboard real, the `graphmpc dashboard` process itself).
The service's RSS is sampled from /proc every --rss-every seconds.

    python -m bench.soak --duration 600 --rate 50 --json soak.json

Stops by itself after --duration seconds; stops every process it started, by PID.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from service.processes import Proc, endpoint, free_port

ROOT = Path(__file__).resolve().parents[1]
CIRCLE = ROOT / "problems" / "circle.yaml"


# ------------------------------------------------------------------------------ processes


def rss_mb(pid: int) -> float | None:
    """VmRSS of a live process in MB, from /proc; None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def start(args: Sequence[str]) -> Proc:
    """`graphmpc ARGS` from the repository root, stderr merged into its collected stdout."""
    return Proc(args, cwd=ROOT, stderr=subprocess.STDOUT)


# -------------------------------------------------------------------------------- traffic


def percentile(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))]


def latency_summary(ms: list[float]) -> dict:
    return {
        "n": len(ms),
        "p50_ms": percentile(ms, 50),
        "p99_ms": percentile(ms, 99),
        "max_ms": max(ms) if ms else None,
        "mean_ms": statistics.fmean(ms) if ms else None,
    }


def open_client(connect: str):
    from schemas.session import open_session, zenoh_config

    return open_session(zenoh_config(mode="client", connect=[connect]))


class Ticker:
    """Fixed-rate ticks on an absolute schedule; a late tick is not made up with a burst."""

    def __init__(self, rate: float, stop: threading.Event):
        self.period, self.stop = 1.0 / rate, stop
        self.next = time.perf_counter()

    def wait(self) -> bool:
        self.next += self.period
        now = time.perf_counter()
        if self.next < now:  # behind: start again from now
            self.next = now
        return not self.stop.wait(max(0.0, self.next - now))


@dataclass(frozen=True)
class Traffic:
    """What one client sends and where: the service's endpoint, the instance, the state x0,
    --rate (Hz) and --timeout (s before a reply counts as lost)."""

    connect: str
    instance: str
    x0: dict
    rate: float
    timeout: float


def query_client(traffic: Traffic, stop: threading.Event, out: dict) -> None:
    """SolveRequests at `rate`, each waited for; per reply its latency, else lost/err."""
    from schemas.keys import JSON, SOLVE, key

    x0, timeout = traffic.x0, traffic.timeout
    session = open_client(traffic.connect)
    k = key(traffic.instance, SOLVE)
    ms: list[float] = []
    lost = errors = sent = 0
    codes: dict[str, int] = {}
    tick, n = Ticker(traffic.rate, stop), 0
    try:
        while tick.wait():
            body = json.dumps({"state": x0, "t": round(0.02 * (n % 50), 3)}).encode()
            n += 1
            sent += 1
            t0 = time.perf_counter()
            replies = list(session.get(k, payload=body, encoding=JSON, timeout=timeout))
            dt = 1000.0 * (time.perf_counter() - t0)
            if not replies:
                lost += 1
                continue
            r = replies[0]
            if r.ok is not None:
                ms.append(dt)
            else:
                errors += 1
                code = json.loads(r.err.payload.to_bytes()).get("code", "?")
                codes[code] = codes.get(code, 0) + 1
    finally:
        session.close()
    out.update(sent=sent, lost=lost, errors=errors, error_codes=codes, **latency_summary(ms))
    out["latencies_ms"] = ms


def stream_client(traffic: Traffic, stop: threading.Event, out: dict) -> None:
    """StateUpdates at `rate`; each one's plan (its seq) timed from put to arrival."""
    from schemas.keys import JSON, PLAN, STATE, key

    instance, x0 = traffic.instance, traffic.x0
    session = open_client(traffic.connect)
    sent_at: dict[int, float] = {}
    got: dict[int, float] = {}
    newest = [-1]
    lock = threading.Lock()

    def on_plan(sample) -> None:
        seq = json.loads(sample.payload.to_bytes()).get("seq", 0)
        now = time.perf_counter()
        with lock:
            if seq in sent_at and seq not in got:
                got[seq] = now
                newest[0] = max(newest[0], seq)

    sub = session.declare_subscriber(key(instance, PLAN), on_plan)
    pub = session.declare_publisher(key(instance, STATE), encoding=JSON)
    time.sleep(0.5)  # the subscription reaches the service before the first put
    tick, seq = Ticker(traffic.rate, stop), 1  # seq 0 is a solve query's plan
    try:
        while tick.wait():
            body = json.dumps({"state": x0, "t": round(0.02 * (seq % 50), 3), "seq": seq})
            with lock:
                sent_at[seq] = time.perf_counter()
            pub.put(body.encode())
            seq += 1
        time.sleep(traffic.timeout)  # the last plans
    finally:
        sub.undeclare()
        pub.undeclare()
        session.close()
    with lock:
        ms = [1000.0 * (got[s] - sent_at[s]) for s in got]
        answered = set(got)
        newest_seen = newest[0]
    # a put with no plan of its own is superseded if a newer put's plan came, else lost
    unanswered = [s for s in sent_at if s not in answered]
    superseded = sum(1 for s in unanswered if s < newest_seen)
    out.update(
        sent=len(sent_at),
        answered=len(answered),
        superseded=superseded,
        lost=len(unanswered) - superseded,
        **latency_summary(ms),
    )
    out["latencies_ms"] = ms


def plan_watcher(connect: str, instance: str, stop: threading.Event, out: dict) -> None:
    """What the dashboard does with the feed: read the problem, decode every Plan."""
    from schemas.keys import JSON, PLAN, PROBLEM, key
    from schemas.messages import Plan, ProblemInfo

    session = open_client(connect)
    count, bad = [0], [0]

    def on_plan(sample) -> None:
        try:
            Plan.model_validate_json(sample.payload.to_bytes())
            count[0] += 1
        except Exception:  # noqa: BLE001 - a plan that breaks its schema is counted
            bad[0] += 1

    replies = list(session.get(key(instance, PROBLEM), encoding=JSON, timeout=10))
    if replies and replies[0].ok is not None:
        ProblemInfo.model_validate_json(replies[0].ok.payload.to_bytes())
    sub = session.declare_subscriber(key(instance, PLAN), on_plan)
    stop.wait()
    time.sleep(0.5)
    sub.undeclare()
    session.close()
    out.update(plans=count[0], invalid_plans=bad[0])


# ------------------------------------------------------------------------------------ run


def slope_mb_per_min(samples: list[tuple[float, float]]) -> float | None:
    if len(samples) < 3:
        return None
    ts, ys = [t for t, _ in samples], [y for _, y in samples]
    mt, my = statistics.fmean(ts), statistics.fmean(ys)
    var = sum((t - mt) ** 2 for t in ts)
    return (
        60.0 * sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=True)) / var if var else None
    )


def run(args: argparse.Namespace) -> dict:
    from schemas.load import load_problem

    problem = load_problem(args.problem)
    instance = problem.name
    x0 = {k: list(v) for k, v in problem.initial_state.items()}
    port = free_port()
    connect = endpoint(port)
    procs: list[Proc] = []
    stop = threading.Event()
    results: dict[str, dict] = {"query": {}, "stream": {}, "watcher": {}}
    try:
        service = start(["serve", str(args.problem), "--listen", connect, "--log", "warning"])
        procs.append(service)
        service.wait_line("ready", 120.0)
        if args.dashboard == "real":
            procs.append(start(["dashboard", "--connect", connect, "--port", str(free_port())]))
        traffic = Traffic(connect, instance, x0, args.rate, args.timeout)
        threads = [
            threading.Thread(target=query_client, args=(traffic, stop, results["query"])),
            threading.Thread(target=stream_client, args=(traffic, stop, results["stream"])),
        ]
        if args.dashboard == "subscriber":
            threads.append(
                threading.Thread(
                    target=plan_watcher, args=(connect, instance, stop, results["watcher"])
                )
            )
        for th in threads:
            th.start()
        rss: list[tuple[float, float]] = []
        t0 = time.monotonic()
        next_sample = t0
        while (now := time.monotonic()) < t0 + args.duration and service.alive():
            if now >= next_sample:
                mb = rss_mb(service.pid)
                if mb is not None:
                    rss.append((now - t0, mb))
                next_sample += args.rss_every
            time.sleep(min(0.2, max(0.0, next_sample - time.monotonic())))
        stop.set()
        for th in threads:
            th.join(args.timeout + 30)
        mb = rss_mb(service.pid)
        if mb is not None:
            rss.append((time.monotonic() - t0, mb))
        alive = service.alive()
    finally:
        stop.set()
        for p in reversed(procs):
            p.stop()
    # growth after the warm-up (the first tenth, at least one sample): the kernel, the caches
    # and zenoh's buffers fill in the first seconds, a leak keeps growing after
    warm = [s for s in rss if s[0] >= min(args.duration * 0.1, 60.0)] or rss
    for r in ("query", "stream"):
        results[r].pop("latencies_ms", None)
    report = {
        "problem": str(args.problem),
        "duration_s": args.duration,
        "rate_hz": args.rate,
        "dashboard": args.dashboard,
        "service_alive_at_end": alive,
        "rss_mb": {
            "start": rss[0][1] if rss else None,
            "after_warmup": warm[0][1] if warm else None,
            "end": rss[-1][1] if rss else None,
            "max": max(y for _, y in rss) if rss else None,
            "growth_after_warmup": (warm[-1][1] - warm[0][1]) if warm else None,
            "slope_mb_per_min": slope_mb_per_min(warm),
            "samples": len(rss),
        },
        **results,
        "load_average": os.getloadavg(),
    }
    return report


def print_report(report: dict) -> None:
    r, q, s = report["rss_mb"], report["query"], report["stream"]
    fmt = lambda x: "-" if x is None else f"{x:.1f}"  # noqa: E731
    print(
        f"soak {report['duration_s']:g} s at {report['rate_hz']:g} Hz "
        f"(load average {', '.join(f'{x:.2f}' for x in report['load_average'])})\n"
        f"  service RSS: {fmt(r['after_warmup'])} MB after warm-up -> {fmt(r['end'])} MB at the "
        f"end (growth {fmt(r['growth_after_warmup'])} MB, slope {fmt(r['slope_mb_per_min'])} "
        f"MB/min, max {fmt(r['max'])} MB)\n"
        f"  solve queries: {q.get('sent')} sent, p50 {fmt(q.get('p50_ms'))} ms, p99 "
        f"{fmt(q.get('p99_ms'))} ms, max {fmt(q.get('max_ms'))} ms, lost {q.get('lost')}, "
        f"errors {q.get('errors')} {q.get('error_codes') or ''}\n"
        f"  state puts: {s.get('sent')} sent, {s.get('answered')} planned, p50 "
        f"{fmt(s.get('p50_ms'))} ms, p99 {fmt(s.get('p99_ms'))} ms, superseded "
        f"{s.get('superseded')}, lost {s.get('lost')}\n"
        f"  dashboard: {report['watcher'] or report['dashboard']}; service alive at the end: "
        f"{report['service_alive_at_end']}"
    )


def traffic_parser(
    doc: str, duration: float, duration_help: str, rate: float
) -> argparse.ArgumentParser:
    """The flags soak and load share: --problem, --duration, --rate, --timeout, --json."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--problem", type=Path, default=CIRCLE)
    p.add_argument("--duration", type=float, default=duration, help=duration_help)
    p.add_argument("--rate", type=float, default=rate, help=f"Hz per client (default {rate:g})")
    p.add_argument("--timeout", type=float, default=2.0, help="s before a reply counts as lost")
    p.add_argument("--json", type=Path, help="write the report here")
    return p


def finish(report: dict, show: Callable[[dict], None], path: Path | None, ok: bool) -> int:
    """Print the report, write it as JSON to path if given; exit code 0 if ok."""
    show(report)
    if path:
        path.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if ok else 1


def main(argv: Sequence[str] | None = None) -> int:
    p = traffic_parser(__doc__, 600.0, "seconds (default 600)", 50.0)
    p.add_argument("--rss-every", type=float, default=5.0, help="s between RSS samples")
    p.add_argument(
        "--dashboard",
        choices=("subscriber", "real", "none"),
        default="subscriber",
        help="subscriber: decode every plan in this process; real: `graphmpc dashboard`",
    )
    args = p.parse_args(argv)
    report = run(args)
    return finish(report, print_report, args.json, report["service_alive_at_end"])


if __name__ == "__main__":
    sys.exit(main())
