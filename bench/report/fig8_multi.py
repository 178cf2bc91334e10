"""Fig. 8: the flight through five obstacles inside the box geofence (problems/multi_obstacle)."""

from __future__ import annotations

import numpy as np

from bench.report import style
from bench.report.runs import Config, Job, problem

NAME = "fig8_multi_obstacle"
TITLE = "Fig. 8 — multi-obstacle flight inside a geofence (graphmpc)"


def jobs(cfg: Config) -> list[Job]:
    return [Job("graphmpc", problem("multi_obstacle"), cfg.pick(220, 210))]


def draw(results: dict, cfg: Config):
    r = results["graphmpc"]
    prob = r.problem
    lo, hi = np.array(prob.geofence.min, float), np.array(prob.geofence.max, float)
    p = r.positions()
    fig = style.canvas(TITLE)
    grid = fig.add_gridspec(2, 2, width_ratios=[1.0, 1.15])
    top, side, dist = (
        fig.add_subplot(grid[:, 0]),
        fig.add_subplot(grid[0, 1]),
        fig.add_subplot(grid[1, 1]),
    )
    for o in prob.obstacles:
        hatch = style.CYLINDER if o.shape == "cylinder" else {}
        style.disc(top, o.center[:2], o.radius, label=f"{o.shape}s", **hatch)
        if o.shape == "cylinder":
            style.column(side, o.center[0], o.radius, lo[2] - 0.2, hi[2] + 0.2, f"{o.shape}s")
        else:
            style.disc(side, (o.center[0], o.center[2]), o.radius, label=f"{o.shape}s")
        top.annotate(o.name, o.center[:2], ha="center", va="center", fontsize=8)
        z = hi[2] - 0.3 if o.shape == "cylinder" else o.center[2]
        side.annotate(o.name, (o.center[0], z), ha="center", va="center", fontsize=8)
    style.box(top, lo[:2], hi[:2])
    style.box(side, lo[[0, 2]], hi[[0, 2]])
    way = np.array([w.position for w in prob.reference.points])
    for ax, k in ((top, 1), (side, 2)):
        ax.plot(way[:, 0], way[:, k], **style.REFERENCE | {"marker": "s", "ms": 5})
        ax.plot(p[:, 0], p[:, k], color=style.COLORS["graphmpc"], label="graphmpc path")
    style.top_view(top)
    style.top_view(side, ylabel="z [m]")
    top.set_title("top view")
    side.set_title("side view (cylinders are vertical, unbounded)")
    side.set_ylim(lo[2] - 0.4, hi[2] + 0.4)
    style.dedupe_legend(top, loc="upper left")
    c = r.clearances
    walls = np.min(np.minimum(p - lo, hi - p), axis=1)[1:]
    dist.plot(r.t_ticks, c, color=style.COLORS["graphmpc"], label="nearest obstacle surface")
    dist.plot(r.t_ticks, walls, color="k", ls="-.", lw=1.2, label="nearest geofence wall")
    margin = next(f.margin for f in prob.factors if f.type == "vcbf")
    dist.axhline(margin, color="#b2182b", lw=1.0, ls=":", label="margin")
    dist.axhline(0.0, color="#b2182b", lw=1.0)
    dist.set(xlabel="t [s]", ylabel="distance [m]", title="distance over time")
    dist.legend(loc="upper right")
    i = int(np.argmin(c))
    reading = (
        f"Minimum distance to an obstacle's surface {c[i]:.3f} m ({_nearest(prob, p[i + 1])}, at "
        f"t = {r.t_ticks[i]:.2f} s), minimum distance to a geofence wall {walls.min():.3f} m, "
        f"position RMSE {r.rmse():.3f} m over {len(c)} ticks."
    )
    return fig, reading


def _nearest(prob, x: np.ndarray) -> str:
    """The obstacle nearest to point x (cylinders by their horizontal distance)."""
    gaps = []
    for o in prob.obstacles:
        d = x - np.array(o.center, float)
        gaps.append(np.linalg.norm(d[:2] if o.shape == "cylinder" else d) - o.radius)
    return prob.obstacles[int(np.argmin(gaps))].name
