"""`hard: true` control bounds at several sigmas (issue 27): the pendulum-on-cart swing-up in
closed loop, realtime mode (1 iteration), with and without the prepared tick, per sigma its
diverged ticks, its `constraint_violation` ticks, its largest plan control and its swing-up time
(the first time after which |theta| < 0.1 rad, mod 2 pi, for the rest of the run).

    python -m bench.hard_sigma [--problems pendulum_on_cart cartpole] [--ticks 60]
                               [--sigmas 1e-3 1e-2 1] [--mode realtime|converge]
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from bench.closed_loop import graphmpc_controller, run
from schemas.load import load_problem
from schemas.problem import Problem

SIGMAS = (1e-3, 1e-2, 1.0)
UPRIGHT = 0.1  # rad


def hard_bounds(problem: Problem, sigma: float, mode: str = "realtime") -> Problem:
    """The problem with its control bounds `hard: true` at `sigma`, solved in `mode` (realtime:
    1 iteration, the rest of the solver settings as shipped)."""
    data = problem.model_dump(mode="json", exclude_unset=True)
    for f in data["factors"]:
        if f["type"] == "control_bounds":
            f["sigma"], f["hard"] = sigma, True
    solver = data.setdefault("solver", {})
    solver["mode"] = mode
    if mode == "realtime":
        solver["iterations"] = 1
        solver.pop("max_iterations", None)
    return Problem.model_validate(data)


def swing_up_time(trajectory: list[dict]) -> float | None:
    """The first time after which the pole stays within UPRIGHT of upright (None: never)."""
    theta = np.array([e["state"]["q"][1] for e in trajectory])
    err = np.abs(np.arctan2(np.sin(theta), np.cos(theta)))
    up = err < UPRIGHT
    first = next((i for i in range(len(up)) if up[i:].all()), None)
    return None if first is None else float(trajectory[first]["t"])


def fly(problem: Problem, ticks: int, prepare: bool) -> dict:
    """One closed loop: its counts, largest |u| of any plan's first control, swing-up time."""
    result = run(problem, graphmpc_controller(problem, prepare=prepare), "hard", ticks)
    statuses = [t.status for t in result.ticks]
    summary = result.summary(trajectory=False)
    return {
        "diverged": statuses.count("diverged"),
        "constraint_violation": statuses.count("constraint_violation"),
        "failed": result.failures,
        "bound_violation": summary["max_control_bound_violation"],
        "iterations": summary["iterations"]["median"],
        "tick_ms": summary["tick_ms"]["median"],
        "swing_up_s": swing_up_time(result.trajectory),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", default=["pendulum_on_cart", "cartpole"])
    ap.add_argument("--ticks", type=int, default=60)
    ap.add_argument("--sigmas", nargs="+", type=float, default=list(SIGMAS))
    ap.add_argument("--mode", choices=["realtime", "converge"], default="realtime")
    args = ap.parse_args()
    print(f"{'problem':18s} {'sigma':>7s} {'prep':>5s} {'div':>4s} {'cv':>4s} {'fail':>4s} "
          f"{'u viol':>8s} {'iters':>5s} {'ms':>6s} {'up s':>6s}")  # fmt: skip
    for name in args.problems:
        shipped = load_problem(f"problems/{name}.yaml")
        for sigma in args.sigmas:
            problem = hard_bounds(shipped, sigma, args.mode)
            for prepare in (False, True):
                r = fly(problem, args.ticks, prepare)
                up = r["swing_up_s"]
                print(
                    f"{name:18s} {sigma:7.0e} {str(prepare):>5s} {r['diverged']:4d} "
                    f"{r['constraint_violation']:4d} {r['failed']:4d} "
                    f"{r['bound_violation']:8.1e} {r['iterations']:5.0f} {r['tick_ms']:6.2f} "
                    f"{'never' if up is None or math.isnan(up) else f'{up:.2f}':>6s}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
