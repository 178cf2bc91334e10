"""Fig. 6: the γ sweep against the ball in elliptical motion (problems/moving_obstacle.yaml)."""

from __future__ import annotations

import numpy as np

from bench.report import style
from bench.report.runs import Config, Job, with_barrier
from service.obstacles import obstacle_truth

NAME = "fig6_moving_obstacle"
TITLE = "Fig. 6 — moving ball, velocity-extended CBF, γ sweep"
GAMMAS = (0.0, 0.5, 1.3)


def jobs(cfg: Config) -> list[Job]:
    ticks = cfg.pick(200, 140)
    return [Job(f"gamma={g}", with_barrier("moving_obstacle", "gamma", g), ticks) for g in GAMMAS]


def draw(results: dict, cfg: Config):
    fig = style.canvas(TITLE)
    grid = fig.add_gridspec(2, 2)
    top, side = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    dist = fig.add_subplot(grid[1, :])
    first = results[f"gamma={GAMMAS[0]}"].problem
    ball = first.obstacles[0]
    t_all = results[f"gamma={GAMMAS[0]}"].t
    orbit = np.array([obstacle_truth(ball, t)[0] for t in np.linspace(0, 4.0, 200)])
    top.plot(orbit[:, 0], orbit[:, 1], color="#b2182b", lw=0.8, ls=":", label="ball's ellipse")
    ref = first.reference
    for ax, k in ((top, 1), (side, 2)):
        ax.plot([ref.start[0], ref.end[0]], [ref.start[k], ref.end[k]], **style.REFERENCE)
    mins, times, encounter = [], [], []
    for g, color in zip(GAMMAS, style.sweep_colors(len(GAMMAS)), strict=True):
        r = results[f"gamma={g}"]
        p, c = r.positions(), r.clearances
        i = int(np.argmin(c))
        mins.append(float(c[i]))
        encounter.append(_first_minimum(r.t_ticks, c))
        times.append(float(r.t_ticks[i]))
        centre = obstacle_truth(ball, r.t_ticks[i])[0]
        for ax, k in ((top, 1), (side, 2)):
            ax.plot(p[:, 0], p[:, k], color=color, label=f"γ = {g}")
            ring = dict(facecolor="none", edgecolor=color, lw=1.5, alpha=1.0)
            style.disc(ax, (centre[0], centre[k]), ball.radius, **ring)
            ax.plot(p[i + 1, 0], p[i + 1, k], "o", color=color, ms=6)
        dist.plot(
            r.t_ticks, c, color=color, label=f"γ = {g} (min {c[i]:.2f} m at {times[-1]:.2f} s)"
        )
    style.top_view(top)
    style.top_view(side, ylabel="z [m]")
    top.set_title("top view (ball and vehicle at each γ's closest approach)")
    side.set_title("side view")
    top.legend(loc="lower right", fontsize=8)
    margin = next(f.margin for f in first.factors if f.type == "vcbf")
    dist.axhline(0.0, color="#b2182b", lw=1.0, label="surface")
    dist.axhline(margin, color="#b2182b", lw=1.0, ls=":", label="margin")
    dist.set(xlabel="t [s]", ylabel="distance to the ball's surface [m]", title="distance")
    dist.set_xlim(0, t_all[-1])
    dist.legend(loc="upper right")
    order = ", ".join(f"γ = {g}: {m:.3f} m" for g, m in zip(GAMMAS, mins, strict=True))
    if all(np.diff(mins) > 0):
        verdict = "a larger γ gives a larger minimum distance, as in the paper"
    else:
        verdict = (
            "unlike the paper, a larger γ does not give a larger minimum distance here: "
            "a positive γ also relaxes the barrier while the vehicle and the ball separate"
        )
    early = ", ".join(f"{d:.2f} m at {t:.2f} s" for t, d in encounter)
    trend = "grows" if all(np.diff([d for _, d in encounter]) > 0) else "does not grow"
    return fig, (
        f"Minimum distance to the ball's surface: {order} — {verdict}. At the first encounter "
        f"(the first minimum of each curve: {early}) the distance {trend} with γ."
    )


def _first_minimum(t: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """The first local minimum of a distance curve: (time, distance)."""
    for i in range(1, len(c) - 1):
        if c[i] < c[i - 1] and c[i] <= c[i + 1]:
            return float(t[i]), float(c[i])
    i = int(np.argmin(c))
    return float(t[i]), float(c[i])
