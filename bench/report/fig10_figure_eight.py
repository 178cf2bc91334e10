"""Fig. 10: figure-eight tracking, graphmpc vs IPOPT vs DFBC, nominal and disturbed plant."""

from __future__ import annotations

import numpy as np

from bench.report import style
from bench.report.runs import DISTURBED, Config, Job, problem
from service.reference import ReferenceTrajectory

NAME = "fig10_figure_eight"
TITLE = "Fig. 10 — figure-eight tracking: graphmpc vs IPOPT vs DFBC"
CONTROLLERS = ("graphmpc", "casadi", "dfbc")
PLANTS = {
    "nominal": None,
    "rate lag 0.05 s, wind (1.0, 0.5, 0) m/s": DISTURBED,
}


def jobs(cfg: Config) -> list[Job]:
    prob, ticks = problem("figure_eight"), cfg.pick(320, 160)
    return [
        Job(f"{c}/{k}", prob, ticks, c, plant) for k, plant in PLANTS.items() for c in CONTROLLERS
    ]


def draw(results: dict, cfg: Config):
    fig, ax = style.figure(TITLE, 2, 2, height_ratios=[1.3, 1.0])
    parts = []
    for j, k in enumerate(PLANTS):
        path, err = ax[0, j], ax[1, j]
        first = results[f"{CONTROLLERS[0]}/{k}"]
        ref = ReferenceTrajectory(first.problem)
        pr = np.array([ref.kinematics(t).p for t in first.t])
        path.plot(pr[:, 0], pr[:, 1], **style.REFERENCE)
        rmse, top = [], 0.0
        for c in CONTROLLERS:
            r = results[f"{c}/{k}"]
            p = r.positions()
            rmse.append(r.rmse())
            top = max(top, float(r.errors.max()))
            lw = 2.6 if c == "graphmpc" else 1.3  # under IPOPT's line where the two coincide
            path.plot(p[:, 0], p[:, 1], color=style.COLORS[c], label=style.LABELS[c], lw=lw)
            err.plot(
                r.t_ticks,
                r.errors,
                color=style.COLORS[c],
                lw=lw,
                label=f"{style.LABELS[c]} (RMSE {rmse[-1]:.3f} m)",
            )
        style.top_view(path)
        path.set_title(f"paths, {k}")
        path.legend(loc="upper right")
        err.set(xlabel="t [s]", ylabel="position error [m]", title=f"tracking error, {k}")
        err.set_ylim(0.0, 1.4 * top)  # headroom for the legend
        err.legend(loc="upper right")
        best = CONTROLLERS[int(np.argmin(rmse))]
        each = ", ".join(
            f"{style.LABELS[c]} {e:.3f} m" for c, e in zip(CONTROLLERS, rmse, strict=True)
        )
        parts.append(f"{k}: {each} (lowest: {style.LABELS[best]})")
    ticks = len(results[f"{CONTROLLERS[0]}/nominal"].errors)
    return fig, f"Position RMSE over {ticks} ticks — " + "; ".join(parts) + "."
