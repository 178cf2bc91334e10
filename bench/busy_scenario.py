"""Issue 14's crash scenario, run N times: a flying stack beside a second, busy service.

`graphmpc sim` plus `graphmpc serve problems/circle.yaml --mavsdk ... --offboard` fly the circle
while another `graphmpc serve` on the same machine compiles heavy problem swaps back to back (the
load under which the simulated vehicle once hit the ground at 16.3 m/s). Per run it prints the
simulator's hard ground contacts and failure-detector trips, the bridge's deadline warnings and
failsafes, and the last position the simulator printed.

    python -m bench.busy_scenario --runs 5 --fly 25

Every process is started here and stopped here by its PID; only 127.0.0.1 is used. Logs go to a
temporary directory (printed), which is kept for reading.
"""

from __future__ import annotations

import argparse
import random
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from service.processes import endpoint, free_port, free_udp_port, python_cli, stop_process

ROOT = Path(__file__).resolve().parents[1]
CIRCLE = ROOT / "problems" / "circle.yaml"
CLI = python_cli()


def _swap_forever(endpoint: str, done: threading.Event, counts: list[int]) -> None:
    """Heavy swaps (N = 40..80, a new sigma so every one compiles a fresh kernel) until done."""
    from clients import Client

    text = CIRCLE.read_text()
    time.sleep(3.0)
    with Client(endpoint, timeout=60.0) as c:
        c.wait_for("busy", timeout=60.0)
        while not done.is_set():
            steps = random.choice([40, 60, 80])
            sigma = f"sigma: {random.uniform(0.04, 0.06):.6f}}}"
            y = text.replace("steps: 20", f"steps: {steps}").replace("sigma: 0.05}", sigma)
            try:
                c.swap_problem("busy", y)
                counts[0] += 1
            except Exception:  # a refused or timed-out swap is counted, not fatal
                counts[1] += 1


def run_once(run: int, fly_s: float, logs: Path) -> dict[str, object]:
    udp, flying, busy = free_udp_port(), free_port(), free_port()
    files = {k: (logs / f"{k}{run}.log").open("w") for k in ("sim", "serve", "busy")}
    procs = [
        subprocess.Popen(
            [*CLI, "serve", str(CIRCLE), "--instance", "busy"]
            + ["--listen", endpoint(busy), "--log", "warning"],
            stdout=files["busy"],
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        ),
        subprocess.Popen(
            [*CLI, "sim", "--target", f"127.0.0.1:{udp}"],
            stdout=files["sim"],
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        ),
        subprocess.Popen(
            [*CLI, "serve", str(CIRCLE), "--listen", endpoint(flying)]
            + ["--mavsdk", f"udpin://127.0.0.1:{udp}", "--offboard"],
            stdout=subprocess.DEVNULL,
            stderr=files["serve"],
            cwd=ROOT,
        ),
    ]
    done, counts = threading.Event(), [0, 0]
    swapper = threading.Thread(
        target=_swap_forever, args=(endpoint(busy), done, counts), daemon=True
    )
    swapper.start()
    try:
        time.sleep(fly_s)
    finally:
        done.set()
        stop_process(procs[2])  # the flying service first: its bridge commands hold
        time.sleep(1.0)
        stop_process(procs[1])
        stop_process(procs[0])
        swapper.join(70.0)
        for f in files.values():
            f.close()
    sim = (logs / f"sim{run}.log").read_text()
    serve = (logs / f"serve{run}.log").read_text()
    last = [ln for ln in sim.splitlines() if ln.startswith("[sim]")][-1:]
    return {
        "swaps": counts[0],
        "swap_errors": counts[1],
        "hard_contacts": re.findall(r"hard ground contact at [\d.]+ m/s", sim),
        "flips": re.findall(r"failure detector[^\n]*", sim),
        "deadline_warnings": len(re.findall(r"missed its \d+ ms deadline", serve)),
        "failsafes": re.findall(r"FAILSAFE[^\n]*", serve),
        "last": last[0] if last else "",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--fly", type=float, default=25.0, help="seconds of flight per run")
    args = ap.parse_args(argv)
    logs = Path(tempfile.mkdtemp(prefix="graphmpc-busy-"))
    print(f"logs in {logs}")
    crashed = 0
    for run in range(args.runs):
        r = run_once(run, args.fly, logs)
        crashed += bool(r["hard_contacts"] or r["flips"])
        print(f"run {run}: " + ", ".join(f"{k} {v}" for k, v in r.items()), flush=True)
    print(f"{crashed} of {args.runs} runs touched the ground at speed or flipped")
    return 1 if crashed else 0


if __name__ == "__main__":
    sys.exit(main())
