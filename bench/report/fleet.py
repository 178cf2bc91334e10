"""The fleet figure (docs/fleet.md): paths and the closest pair's distance over time, from the
summaries `graphmpc run A.yaml B.yaml ... --summary FILE` writes.

    python -m bench.report.fleet heard.json deaf.json --out docs/figures/fleet_rovers.png

Each summary is one column: the vehicles' paths (start dot, goal ring), then the minimum
pairwise distance at each tick against the contact distance and the barrier's goal.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bench.report import style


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


def draw(summaries: list[tuple[str, dict]], goal: float | None, title: str):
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
    fig = draw(loaded, args.goal, args.title)
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
