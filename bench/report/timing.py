"""Timing: tick-time CDF on circle.yaml and the horizon / obstacle sweeps, graphmpc vs IPOPT."""

from __future__ import annotations

import numpy as np

from bench.report import style
from bench.report.runs import Config, Job, problem
from bench.sweeps import SWEEPS

NAME = "timing"
TITLE = (
    "Timing — tick time (wall clock around the solve), graphmpc plain and prepared vs IPOPT, "
    "circle.yaml"
)
CONTROLLERS = ("graphmpc", "graphmpc-rti", "casadi")
XLABEL = {"horizon": "horizon steps N", "obstacles": "obstacles"}


def levels(cfg: Config) -> dict[str, tuple[int, ...]]:
    return {
        "horizon": cfg.pick((10, 20, 40, 80), (10, 20, 40)),
        "obstacles": cfg.pick((0, 1, 4, 16), (0, 1, 4)),
    }


def jobs(cfg: Config) -> list[Job]:
    circle = problem("circle")
    out = [Job(f"cdf/{c}", circle, cfg.pick(600, 80), c) for c in CONTROLLERS]
    for sweep, values in levels(cfg).items():
        for v in values:
            variant = SWEEPS[sweep](circle, v)
            out += [Job(f"{sweep}={v}/{c}", variant, cfg.pick(200, 40), c) for c in CONTROLLERS]
    return out


def draw(results: dict, cfg: Config):
    fig = style.canvas(TITLE)
    grid = fig.add_gridspec(2, 2)
    cdf = fig.add_subplot(grid[0, :])
    stats = {}
    for c in CONTROLLERS:
        ms = np.sort(results[f"cdf/{c}"].tick_ms)
        stats[c] = (np.median(ms), np.percentile(ms, 99))
        frac = np.arange(1, ms.size + 1) / ms.size
        label = f"{style.LABELS[c]} (median {stats[c][0]:.2f} ms, p99 {stats[c][1]:.2f} ms)"
        cdf.step(ms, frac, where="post", color=style.COLORS[c], label=label)
    style.plain_log(cdf, "x")
    cdf.set(xlabel="tick time [ms]", ylabel="fraction of ticks ≤ t", ylim=(0, 1.02))
    n = len(results[f"cdf/{CONTROLLERS[0]}"].tick_ms)
    cdf.set_title(f"tick-time CDF, {n} closed-loop ticks each")
    cdf.legend(loc="lower right")
    parts = []
    for j, (sweep, values) in enumerate(levels(cfg).items()):
        ax = fig.add_subplot(grid[1, j])
        ends = []
        for c in CONTROLLERS:
            med = [float(np.median(results[f"{sweep}={v}/{c}"].tick_ms)) for v in values]
            ax.plot(values, med, "o-", color=style.COLORS[c], label=style.LABELS[c])
            ends.append(f"{style.LABELS[c]} {med[0]:.2f} → {med[-1]:.2f} ms")
        ax.set_ylim(bottom=0.0)
        ax.set_xticks(values)
        ax.set(xlabel=XLABEL[sweep], ylabel="median tick [ms]", title=f"{sweep} sweep")
        ax.legend(loc="best")
        parts.append(f"{sweep} {values[0]} → {values[-1]}: " + ", ".join(ends))
    g, r, i = stats["graphmpc"], stats["graphmpc-rti"], stats["casadi"]
    reading = (
        f"circle.yaml: graphmpc median {g[0]:.2f} ms (p99 {g[1]:.2f}), prepared (the feedback "
        f"phase) {r[0]:.2f} ms (p99 {r[1]:.2f}), IPOPT median {i[0]:.2f} ms (p99 {i[1]:.2f}); "
        f"median / IPOPT median = {g[0] / i[0]:.2f} plain, {r[0] / i[0]:.2f} prepared; "
        "median tick, " + "; ".join(parts) + "."
    )
    return fig, reading
