"""N rovers on a circle, each crossing to the opposite point through the centre at once: a fleet
of any size from the 4-rover scenario's problem (docs/fleet.md), flown by `graphmpc run`.

    python -m bench.fleet_circle --vehicles 16 --radius 5 --duration 20 [--no-neighbours]
        [--processes 2]

Each rover is problems/fleet/rover_a.yaml with its own name, line and start, so all of them
share one kernel (the reference and the initial state are parameters, not code). The problem
files go to a temporary directory; the run's summary (docs/fleet.md) is printed as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

from service.processes import endpoint, free_port, python_cli

TEMPLATE = Path(__file__).resolve().parents[1] / "problems" / "fleet" / "rover_a.yaml"


def rover(
    i: int,
    n: int,
    radius: float,
    lane: float,
    speed: float,
    slots: int | None,
    hard: bool | None = None,
) -> dict:
    """Rover i of n: from angle 2 pi i / n on the circle to the opposite point, `lane` m to the
    right of the diameter."""
    data = yaml.safe_load(TEMPLATE.read_text())
    th = 2 * math.pi * i / n
    dx, dy = -math.cos(th), -math.sin(th)
    rx, ry = dy, -dx
    start = [radius * math.cos(th) + lane * rx, radius * math.sin(th) + lane * ry]
    end = [-radius * math.cos(th) + lane * rx, -radius * math.sin(th) + lane * ry]
    data["name"] = f"fleet_rover_{i:02d}"
    data["description"] = f"Rover {i} of {n} crossing a {radius:g} m circle."
    data["reference"] = {"type": "line", "start": start, "end": end, "speed": speed}
    data["initial_state"] = {"pose": [*start, math.atan2(dy, dx)]}
    if slots is not None:  # another kernel than the 4-rover scenario's
        data["neighbours"]["slots"] = slots
    if hard is not None:  # the neighbour barriers and the control bounds, hard or soft
        data["neighbours"]["hard"] = hard
        for f in data["factors"]:
            if f["type"] == "control_bounds":
                f["hard"] = hard
    return data


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=8)
    p.add_argument("--radius", type=float, default=4.0, help="m")
    p.add_argument("--lane", type=float, default=0.25, help="m right of each diameter")
    p.add_argument("--ref-speed", type=float, default=0.7, help="m/s along each line")
    p.add_argument("--duration", type=float, default=20.0, help="simulated s")
    p.add_argument("--speed", type=float, default=1.0, help="simulated s per wall s")
    p.add_argument("--routers", type=int, default=0)
    p.add_argument("--processes", type=int, default=1, help="worker processes (real time)")
    p.add_argument("--slots", type=int, help="neighbour slots (default the template's, 3)")
    p.add_argument("--no-neighbours", action="store_true")
    hard = p.add_mutually_exclusive_group()
    hard.add_argument("--hard", dest="hard", action="store_const", const=True,
                      help="hard neighbour barriers and control bounds")  # fmt: skip
    hard.add_argument("--soft", dest="hard", action="store_const", const=False,
                      help="soft neighbour barriers and control bounds")  # fmt: skip
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="graphmpc-fleet-") as tmp:
        files = []
        for i in range(args.vehicles):
            path = Path(tmp) / f"rover_{i:02d}.yaml"
            data = rover(
                i, args.vehicles, args.radius, args.lane, args.ref_speed, args.slots, args.hard
            )
            path.write_text(yaml.safe_dump(data, sort_keys=False))
            files.append(str(path))
        summary = Path(tmp) / "summary.json"
        cmd = [*python_cli(), "run", *files, "--no-dashboard", "--duration", str(args.duration)]
        cmd += ["--speed", str(args.speed), "--routers", str(args.routers)]
        cmd += ["--processes", str(args.processes)]
        cmd += ["--listen", endpoint(free_port()), "--summary", str(summary)]
        if args.no_neighbours:
            cmd.append("--no-neighbours")
        done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=False)
        for line in done.stdout.splitlines():
            if not line.startswith("[sim]"):
                print(line)
        if done.returncode != 0 or not summary.exists():
            return done.returncode or 1
        print(json.dumps(json.loads(summary.read_text()), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
