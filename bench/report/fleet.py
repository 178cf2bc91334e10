"""The fleet figure (docs/fleet.md): paths and the closest pair's distance over time, from the
summaries `graphmpc run A.yaml B.yaml ... --summary FILE` writes.

In `graphmpc report` it flies problems/fleet/rover_{a,b,c,d}.yaml twice in process (the 4-rover
corner swap, hearing each other's plans and deaf to them), faster than real time on loopback
Zenoh. On its own it draws given summaries:

    python -m bench.report.fleet heard.json deaf.json --out docs/figures/fleet_rovers.png

Each summary is one column: the vehicles' paths (start dot, goal ring), then the minimum
pairwise distance at each tick against the contact distance and the barrier's goal.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.report import style
from bench.report.runs import ROOT, Config

NAME = "fleet_rovers"
TITLE = "Fleet — four rovers swap corners through a common centre, avoiding each other's plans"
ROVERS = [ROOT / "problems" / "fleet" / f"rover_{n}.yaml" for n in "abcd"]
DURATION_S = 14.0  # every rover arrives by ~12 s (docs/fleet.md)
SPEED = 4.0  # simulated seconds per wall second: at 6x a loaded machine misses rounds


@dataclass
class FleetJob:
    """One `graphmpc run` of the rover fleet, in this process (`ticks`: its control rounds,
    for the report's progress bar)."""

    key: str
    neighbours: bool
    duration: float = DURATION_S
    speed: float = SPEED

    @property
    def ticks(self) -> int:
        return int(round(self.duration * 10.0))  # the rovers' 10 Hz

    def execute(self, progress: Callable[..., None] | None = None) -> FleetResult:
        from service.commands import run as run_command
        from service.fleet.run import fly_fleet
        from service.processes import endpoint, free_port

        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "summary.json"
            argv = [str(f) for f in ROVERS] + ["--duration", str(self.duration)]
            argv += ["--speed", str(self.speed), "--no-dashboard", "--summary", str(out)]
            argv += ["--listen", endpoint(free_port(), "tcp")]
            if not self.neighbours:
                argv.append("--no-neighbours")
            parser = argparse.ArgumentParser()
            run_command.add_arguments(parser)
            args = parser.parse_args(argv)
            said = io.StringIO()  # its status lines would break the report's progress bar
            with contextlib.redirect_stderr(said), contextlib.redirect_stdout(said):
                code = fly_fleet(args, args.file)
            if code != 0 or not out.is_file():
                raise RuntimeError(f"the fleet run {self.key} failed ({code}): {said.getvalue()}")
            summary = json.loads(out.read_text())
        if progress is not None:
            progress(self.ticks)
        return FleetResult(self, summary)


@dataclass
class FleetResult:
    job: FleetJob
    summary: dict

    @property
    def failures(self) -> int:
        """Ticks a vehicle's failsafe held (the report names them)."""
        return int(sum(self.summary["failsafes"].values()))


def jobs(cfg: Config) -> list[FleetJob]:
    return [FleetJob("heard", True), FleetJob("deaf", False)]


def goal_distance() -> float:
    """The barrier's safe distance less 0.05 m: issue 25's clearance goal for the rovers' hard
    barriers (2 r + margin - 0.05 m, as tests/system/test_fleet.py holds it)."""
    from schemas.load import load_problem

    return load_problem(str(ROVERS[0])).neighbours.safe_distance - 0.05


def arrived_by(summary: dict) -> float | None:
    """When the last vehicle came within 0.3 m of its goal (None: one never did)."""
    times = list(summary["arrived_t"].values())
    return None if not times or any(t is None for t in times) else max(times)


def closest(positions: dict[str, list]) -> np.ndarray:
    """The minimum pairwise distance at each tick (NaN where fewer than two positions)."""
    names = sorted(positions)
    ticks = len(positions[names[0]])
    out = np.full(ticks, np.nan)
    for k in range(ticks):
        pts = [np.asarray(positions[n][k]) for n in names if positions[n][k] is not None]
        for i in range(len(pts)):
            for j in range(i + 1, len(pts)):
                d = float(np.linalg.norm(pts[i] - pts[j]))
                out[k] = d if np.isnan(out[k]) else min(out[k], d)
    return out


def draw_summaries(summaries: list[tuple[str, dict]], goal: float | None, title: str):
    fig, ax = style.figure(title, 2, len(summaries), height_ratios=[1.6, 1.0])
    colors = style.sweep_colors(len(summaries[0][1]["vehicles"]))
    for col, (label, s) in enumerate(summaries):
        paths, dist = ax[0, col], ax[1, col]
        trace = s["trace"]
        for name, color in zip(s["vehicles"], colors, strict=True):
            xy = np.array([p for p in trace["positions"][name] if p is not None])
            paths.plot(xy[:, 0], xy[:, 1], color=color, lw=1.4, label=name)
            paths.plot(*xy[0, :2], "o", color=color, ms=5)
            paths.plot(*xy[-1, :2], "s", color=color, ms=4)
        paths.set_aspect("equal")
        paths.set_title(
            f"{label}: min {s['min_distance_m']:.3f} m, {s['contacts']} contacts", fontsize=10
        )
        paths.set_xlabel("x (m)")
        paths.set_ylabel("y (m)")
        t = np.asarray(trace["t"])
        dist.plot(t, closest(trace["positions"]), color="#1f77b4", label="closest pair")
        dist.axhline(s["contact_distance_m"], color="#d62728", ls="--", lw=1.0,
                     label=f"contact ({s['contact_distance_m']:.2f} m)")  # fmt: skip
        if goal is not None:
            dist.axhline(goal, color="0.3", ls=":", lw=1.0, label=f"goal ({goal:.2f} m)")
        dist.set_ylim(0.0, min(4.0, float(np.nanmax(closest(trace["positions"]))) + 0.5))
        dist.set_xlabel("t (s)")
        dist.set_ylabel("distance (m)")
        dist.legend(loc="upper right")
    ax[0, 0].legend(loc="upper left", fontsize=8)
    return fig


def draw(results: dict, cfg: Config):
    """The report's figure and its reading line, from the two runs."""
    goal = goal_distance()
    heard, deaf = results["heard"].summary, results["deaf"].summary
    fig = draw_summaries(
        [("hearing each other's plans", heard), ("deaf to them", deaf)], goal, TITLE
    )
    late = arrived_by(heard)
    arrival = (
        f"every rover within 0.3 m of its goal by {late:.1f} s"
        if late is not None
        else "not every rover reached its goal"
    )
    reading = (
        f"Four rovers (problems/fleet/rover_*.yaml, hard neighbour barriers) fly "
        f"{heard['t']:.1f} s at {results['heard'].job.speed:g}x real time. Hearing each other's "
        f"plans their closest pair came {heard['min_distance_m']:.3f} m apart (goal ≥ "
        f"{goal:.2f} m, contact below {heard['contact_distance_m']:.2f} m; "
        f"{heard['contacts']} contacts), {arrival}; deaf to them, {deaf['min_distance_m']:.3f} m "
        f"and {deaf['contacts']} contacts. Tick p50 / p99 with neighbours "
        f"{heard['tick_ms_p50']:.2f} / {heard['tick_ms_p99']:.2f} ms."
    )
    return fig, reading


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("summaries", nargs="+", metavar="SUMMARY.json")
    p.add_argument("--label", action="append", help="a title per summary (default its name)")
    p.add_argument("--goal", type=float, help="m, the clearance goal line (2 r + margin - 0.05)")
    p.add_argument("--title", default="Fleet: closest approach through published plans")
    p.add_argument("--out", default="fleet.png")
    args = p.parse_args(argv)
    labels = args.label or [Path(f).stem for f in args.summaries]
    if len(labels) != len(args.summaries):
        p.error("one --label per summary")
    loaded = [
        (lab, json.loads(Path(f).read_text()))
        for lab, f in zip(labels, args.summaries, strict=True)
    ]
    fig = draw_summaries(loaded, args.goal, args.title)
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
