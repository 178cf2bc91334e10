"""Does the dashboard keep up with the plan stream, and does it slow the solver? (docs/dashboard.md)

Starts `graphmpc serve problems/circle.yaml` on a free 127.0.0.1 port and closes the loop with
web.loadgen at --rate Hz three times: without a dashboard, with `graphmpc dashboard` connected
but no browser, and with the dashboard open in headless Chromium. Prints the service's solve
times (from the plans), the plan rate the loop saw, the dashboard's frame rate and CPU use.

    .venv/bin/python -m web.measure --rate 50 --seconds 20
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from service.processes import Proc, endpoint, free_port
from web.loadgen import StateStreamer

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
TICK = os.sysconf("SC_CLK_TCK")


def graphmpc(*args: str) -> Proc:
    """`graphmpc ARGS` from the repository root, stderr merged into its collected stdout."""
    return Proc(args, cwd=ROOT, stderr=subprocess.STDOUT)


def stop(proc: Proc) -> str:
    """SIGTERM by PID (SIGKILL if it hangs), then everything it printed."""
    proc.stop()
    return "\n".join(proc.stdout)


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


@contextmanager
def browser(url: str):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--no-first-run"],
        )
        try:
            page = b.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(url)
            page.wait_for_selector(".js-plotly-plot", timeout=90_000)
            yield page
        finally:
            b.close()


def run_loop(connect: str, rate: float, seconds: float) -> dict[str, float]:
    streamer = StateStreamer(connect, "circle", rate=rate, seconds=seconds)
    t0 = time.monotonic()
    streamer.start().wait()
    elapsed = time.monotonic() - t0
    streamer.close()
    out = streamer.summary()
    out["plans_per_s"] = out["plans"] / elapsed
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m web.measure", description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--no-browser", action="store_true", help="skip the headless-browser run")
    args = ap.parse_args(argv)

    connect = endpoint(free_port())
    service = graphmpc("serve", str(ROOT / "problems" / "circle.yaml"), "--listen", connect)
    rows: list[tuple[str, dict[str, float], str]] = []
    try:
        service.wait_line("ready", 90.0)
        run_loop(connect, args.rate, 3.0)  # warm up the solver and the sessions
        rows.append(("no dashboard", run_loop(connect, args.rate, args.seconds), ""))
        cases = [("dashboard, no browser", False)]
        if not args.no_browser and Path(CHROMIUM).exists():
            cases.append(("dashboard + headless Chromium", True))
        for label, with_browser in cases:
            dash = graphmpc("dashboard", "--connect", connect, "--port", "0")
            try:
                url = re.search(r"http://\S+", dash.wait_line("graphmpc dashboard: http", 90.0))
                assert url, "no URL"
                if with_browser:
                    with browser(url.group(0)):
                        c0 = cpu_seconds(dash.pid)
                        result = run_loop(connect, args.rate, args.seconds)
                        cpu = (cpu_seconds(dash.pid) - c0) / args.seconds
                else:
                    c0 = cpu_seconds(dash.pid)
                    result = run_loop(connect, args.rate, args.seconds)
                    cpu = (cpu_seconds(dash.pid) - c0) / args.seconds
            finally:
                tail = stop(dash)
            drew = re.search(r"drew .*", tail)
            rows.append(
                (label, result, f"dashboard CPU {100 * cpu:.0f}% · {drew.group(0) if drew else ''}")
            )
    finally:
        stop(service)

    print(f"\nclosed loop at {args.rate:g} Hz for {args.seconds:g} s per run, problems/circle.yaml")
    print(f"{'':32} {'solve ms mean':>13} {'p50':>6} {'p95':>6} {'plans/s':>8}")
    for label, r, note in rows:
        mean, p50, p95 = (
            r.get(k, float("nan")) for k in ("solve_ms_mean", "solve_ms_p50", "solve_ms_p95")
        )
        print(f"{label:32} {mean:13.2f} {p50:6.2f} {p95:6.2f} {r['plans_per_s']:8.1f}  {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
