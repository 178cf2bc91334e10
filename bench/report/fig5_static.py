"""Fig. 5: the α sweep around the static pillar (problems/static_obstacle.yaml)."""

from __future__ import annotations

import numpy as np

from bench.report import style
from bench.report.runs import Config, Job, with_barrier

NAME = "fig5_static_obstacle"
TITLE = "Fig. 5 — static obstacle, distance CBF, α sweep"
ALPHAS = (0.3, 0.6, 1.2)


def jobs(cfg: Config) -> list[Job]:
    ticks = cfg.pick(220, 180)  # the slowest (α = 0.3) passes the pillar at ~7 s
    return [Job(f"alpha={a}", with_barrier("static_obstacle", "alpha", a), ticks) for a in ALPHAS]


def draw(results: dict, cfg: Config):
    fig, ax = style.figure(TITLE, 2, 1, height_ratios=[1.0, 1.0])
    top, dist = ax[0, 0], ax[1, 0]
    first = results[f"alpha={ALPHAS[0]}"].problem
    pillar, margin = first.obstacles[0], _margin(first)
    style.disc(top, pillar.center[:2], pillar.radius, margin, label=f"pillar (+{margin} m margin)")
    ref = first.reference
    top.plot([ref.start[0], ref.end[0]], [ref.start[1], ref.end[1]], **style.REFERENCE)
    mins = []
    for a, color in zip(ALPHAS, style.sweep_colors(len(ALPHAS)), strict=True):
        r = results[f"alpha={a}"]
        p, c = r.positions(), r.clearances
        mins.append(float(c.min()))
        top.plot(p[:, 0], p[:, 1], color=color, label=f"α = {a}")
        dist.plot(r.t_ticks, c, color=color, label=f"α = {a} (min {c.min():.2f} m)")
    style.top_view(top)
    top.set_title("top view")
    style.dedupe_legend(top, loc="upper left")
    dist.axhline(0.0, color="#b2182b", lw=1.0, label="surface")
    dist.axhline(margin, color="#b2182b", lw=1.0, ls=":", label="margin")
    dist.set(xlabel="t [s]", ylabel="distance to the pillar's surface [m]", title="distance")
    dist.set_ylim(bottom=min(-0.1, min(mins) - 0.1))
    dist.legend(loc="upper right")
    order = ", ".join(f"α = {a}: {m:.3f} m" for a, m in zip(ALPHAS, mins, strict=True))
    agree = all(np.diff(mins) < 0)
    verdict = (
        "a smaller α keeps a larger distance, as in the paper"
        if agree
        else "unlike the paper, a smaller α does not always keep a larger distance"
    )
    inside = [
        f"α = {a} comes {margin - m:.3f} m inside the {margin} m margin"
        for a, m in zip(ALPHAS, mins, strict=True)
        if m < margin
    ]
    note = f" ({'; '.join(inside)})" if inside else ""
    reading = f"Minimum distance to the pillar's surface: {order}{note} — {verdict}."
    return fig, reading


def _margin(problem) -> float:
    return next(f.margin for f in problem.factors if f.type in ("cbf", "vcbf"))
