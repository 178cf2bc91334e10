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
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CIRCLE = ROOT / "problems" / "circle.yaml"
CLI = [sys.executable, "-c", "import sys; from service.cli import main; main(sys.argv[1:])"]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)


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
    udp, flying, busy = (
        _free_port(k) for k in (socket.SOCK_DGRAM, socket.SOCK_STREAM, socket.SOCK_STREAM)
    )
    files = {k: (logs / f"{k}{run}.log").open("w") for k in ("sim", "serve", "busy")}
    procs = [
        subprocess.Popen(
            [*CLI, "serve", str(CIRCLE), "--instance", "busy"]
            + ["--listen", f"tcp/127.0.0.1:{busy}", "--log", "warning"],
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
            [*CLI, "serve", str(CIRCLE), "--listen", f"tcp/127.0.0.1:{flying}"]
            + ["--mavsdk", f"udpin://127.0.0.1:{udp}", "--offboard"],
            stdout=subprocess.DEVNULL,
            stderr=files["serve"],
            cwd=ROOT,
        ),
    ]
    done, counts = threading.Event(), [0, 0]
    swapper = threading.Thread(
        target=_swap_forever, args=(f"tcp/127.0.0.1:{busy}", done, counts), daemon=True
    )
    swapper.start()
    try:
        time.sleep(fly_s)
    finally:
        done.set()
        _stop(procs[2])  # the flying service first: its bridge commands hold
        time.sleep(1.0)
        _stop(procs[1])
        _stop(procs[0])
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
