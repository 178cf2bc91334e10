"""The paper's scenarios as closed loops: `python -m bench.scenarios` prints the table.

static_obstacle (Fig. 5) swept over alpha, moving_obstacle (Fig. 6) over gamma, and
multi_obstacle (Fig. 8), each against the RK4 plant for `--ticks` ticks.
"""

from __future__ import annotations

import argparse

import yaml

from bench.closed_loop import graphmpc_controller, run
from schemas.problem import Problem

SWEEPS = [
    ("static_obstacle", "alpha", [0.3, 0.6, 1.2]),
    ("moving_obstacle", "gamma", [0.0, 0.5, 1.3]),
    ("multi_obstacle", None, [None]),
]


def scenario(name: str, param: str | None, value: float | None, ticks: int) -> dict:
    data = yaml.safe_load(open(f"problems/{name}.yaml"))
    if param is not None:
        barrier = next(f for f in data["factors"] if f["type"] in ("cbf", "vcbf"))
        barrier[param] = value
    problem = Problem.model_validate(data)
    return run(problem, graphmpc_controller(problem), "graphmpc", ticks).summary()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=200)
    args = ap.parse_args()
    print(f"{'scenario':<18} {'setting':<12} {'min clearance m':>16} {'rmse m':>8} {'failed':>6}")
    for name, param, values in SWEEPS:
        for value in values:
            r = scenario(name, param, value, args.ticks if param else args.ticks + 20)
            setting = f"{param}={value}" if param else "-"
            print(
                f"{name:<18} {setting:<12} {r['min_clearance_m']:>16.3f} "
                f"{r['tracking_rmse_m']:>8.3f} {r['failed_ticks']:>6}"
            )


if __name__ == "__main__":
    main()
