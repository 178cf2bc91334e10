"""The paper's scenarios as closed loops: `python -m bench.scenarios` prints the table.

static_obstacle (Fig. 5) swept over alpha, moving_obstacle (Fig. 6) over gamma, and
multi_obstacle (Fig. 8), each against the RK4 plant for `--ticks` ticks.

`python -m bench.scenarios --hard` prints instead the hard-constraint table of
docs/constraints.md: static_obstacle, moving_obstacle, multi_obstacle and rover with every
barrier's sigma at `--sigma` (0.5), in soft mode, in hard mode (every barrier and the control
bounds `hard: true`), soft and hard interleaved tick by tick so that both are timed under the
same load, and with CasADi + IPOPT (`--no-ipopt` to skip it).
"""

from __future__ import annotations

import argparse

import yaml

from bench.closed_loop import (
    Loop,
    casadi_controller,
    graphmpc_controller,
    hardened,
    run,
    run_interleaved,
    with_barrier_sigma,
)
from schemas.load import load_problem
from schemas.problem import Problem

SWEEPS = [
    ("static_obstacle", "alpha", [0.3, 0.6, 1.2]),
    ("moving_obstacle", "gamma", [0.0, 0.5, 1.3]),
    ("multi_obstacle", None, [None]),
]
HARD_PROBLEMS = ("static_obstacle", "moving_obstacle", "multi_obstacle", "rover")


def scenario(name: str, param: str | None, value: float | None, ticks: int) -> dict:
    data = yaml.safe_load(open(f"problems/{name}.yaml"))
    if param is not None:
        barrier = next(f for f in data["factors"] if f["type"] in ("cbf", "vcbf"))
        barrier[param] = value
    problem = Problem.model_validate(data)
    return run(problem, graphmpc_controller(problem), "graphmpc", ticks).summary()


def hard_rows(name: str, sigma: float, ticks: int, ipopt: bool = True) -> list[dict]:
    """One problem's soft, hard and IPOPT closed loops at barrier sigma `sigma`: per controller
    its summary (bench.closed_loop.Run.summary) and the problem's largest barrier margin."""
    soft = with_barrier_sigma(load_problem(f"problems/{name}.yaml"), sigma)
    hard = hardened(soft)
    margin = max(
        (getattr(f, "margin", 0.0) for f in soft.factors if f.type in ("cbf", "vcbf")),
        default=0.0,
    )
    # soft and hard tick by tick in turn: both times under the same load (a shared machine)
    loops = [
        Loop(soft, graphmpc_controller(soft), "soft"),
        Loop(hard, graphmpc_controller(hard), "hard"),
    ]
    runs = run_interleaved(loops, ticks)
    if ipopt:
        runs.append(run(soft, casadi_controller(soft), "ipopt", ticks))
    return [
        {"problem": name, "mode": r.name, "margin": margin, **r.summary(trajectory=False)}
        for r in runs
    ]


def _sci(x: float | None) -> str:
    return "-" if x is None else f"{x:.1e}"


def print_hard_table(rows: list[dict], sigma: float) -> None:
    print(f"barrier sigma {sigma}; viol: largest first-step barrier violation over all ticks")
    print(
        f"{'problem':<16} {'mode':<6} {'margin':>6} {'clear m':>8} {'rmse m':>7} "
        f"{'median ms':>9} {'p99 ms':>7} {'iters':>5} {'viol':>8} {'u viol':>8} {'cv ticks':>8}"
    )
    for r in rows:
        t = r["tick_ms"]
        print(
            f"{r['problem']:<16} {r['mode']:<6} {r['margin']:>6.2f} {r['min_clearance_m']:>8.3f} "
            f"{r['tracking_rmse_m']:>7.3f} {t['median']:>9.3f} {t['p99']:>7.2f} "
            f"{r['iterations']['median']:>5.0f} {_sci(r['max_first_step_barrier_violation']):>8} "
            f"{_sci(r['max_control_bound_violation']):>8} {r['constraint_violation_ticks']:>8}"
        )
    for name in dict.fromkeys(r["problem"] for r in rows):
        by = {r["mode"]: r for r in rows if r["problem"] == name}
        ratio = by["hard"]["tick_ms"]["median"] / by["soft"]["tick_ms"]["median"]
        print(f"{name}: hard median / soft median = {ratio:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--hard", action="store_true", help="the hard-constraint table instead")
    ap.add_argument("--sigma", type=float, default=0.5, help="--hard: every barrier's sigma")
    ap.add_argument("--no-ipopt", action="store_true", help="--hard: skip CasADi + IPOPT")
    ap.add_argument("--only", nargs="+", choices=HARD_PROBLEMS, help="--hard: these problems")
    args = ap.parse_args()
    if args.hard:
        rows = []
        for name in args.only or HARD_PROBLEMS:
            rows += hard_rows(name, args.sigma, args.ticks, not args.no_ipopt)
        print_hard_table(rows, args.sigma)
        return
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
