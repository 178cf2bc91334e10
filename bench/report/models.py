"""The expression models: rover and car paths (top view), cartpole swing-up states and force."""

from __future__ import annotations

import numpy as np

from bench.report import style
from bench.report.runs import Config, Job, problem

NAME = "expression_models"
TITLE = "Expression models (graphmpc): rover, car, cart-pole"


def jobs(cfg: Config) -> list[Job]:
    return [
        Job("rover", problem("rover"), cfg.pick(180, 170)),
        Job("car", problem("car"), cfg.pick(120, 100)),
        Job("cartpole", problem("cartpole"), cfg.pick(120, 80)),
    ]


def draw(results: dict, cfg: Config):
    fig, ax = style.figure(TITLE, 2, 2)
    lines = []
    for a, key in ((ax[0, 0], "rover"), (ax[0, 1], "car")):
        r = results[key]
        p = r.positions()
        way = np.array([w.position for w in r.problem.reference.points])
        a.plot(way[:, 0], way[:, 1], **style.REFERENCE | {"marker": "s", "ms": 5})
        for o in r.problem.obstacles:
            style.disc(a, o.center[:2], o.radius, label="discs")
        a.plot(p[:, 0], p[:, 1], color=style.COLORS["graphmpc"], label="path")
        a.plot(p[-1, 0], p[-1, 1], "o", color=style.COLORS["graphmpc"], ms=5)
        style.top_view(a)
        a.set_title(f"{key} ({r.problem.state[r.problem.position]} pose), {len(r.errors)} ticks")
        style.dedupe_legend(a, loc="best")
        goal = np.linalg.norm(p[-1] - way[-1])
        clear = f", min clearance {r.clearances.min():.3f} m" if r.clearances.size else ""
        lines.append(f"{key}: RMSE {r.rmse():.3f} m, {goal:.3f} m from the last waypoint{clear}")
    r = results["cartpole"]
    q, F = r.component("q"), np.array([u[0] for u in r.controls])
    states, force = ax[1, 0], ax[1, 1]
    states.plot(r.t, q[:, 0], label="x [m]")
    states.plot(r.t, q[:, 1], label="θ [rad] (0 upright)")
    states.set(xlabel="t [s]", title="cart-pole states")
    states.legend(loc="upper right")
    force.step(r.t_ticks - r.problem.horizon.dt, F, where="post", color="#6a3d9a")
    limit = r.problem.controls["F"].max[0]
    for s in (-1, 1):
        force.axhline(s * limit, color="k", ls=":", lw=1.0)
    force.set(xlabel="t [s]", ylabel="F [N]", title=f"cart-pole force (|F| ≤ {limit:g} N)")
    up = np.abs(np.angle(np.exp(1j * q[:, 1]))) < 0.05
    t_up = next((float(r.t[i]) for i in range(len(up)) if up[i:].all()), None)
    swing = (
        f"θ within 0.05 rad of upright from t = {t_up:.2f} s"
        if t_up is not None
        else (f"not upright by the end (θ = {q[-1, 1]:.2f} rad)")
    )
    lines.append(f"cartpole: {swing}, peak |F| {np.nanmax(np.abs(F)):.1f} N")
    return fig, "; ".join(lines) + "."
