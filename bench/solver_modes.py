"""Issue 9's solver-mode goal as a command: one problem with Gauss-Newton and
Levenberg-Marquardt, each in realtime and converge mode, ticked in turn (same load), beside
CasADi+IPOPT; each tick's median and p99 as a ratio to the Gauss-Newton realtime tick's median,
with the tracking error and clearance that say whether the accuracy is the same.

    python -m bench.solver_modes [problems/circle.yaml] [--ticks 200] [--prepare]
"""

from __future__ import annotations

import argparse

import numpy as np

from bench.closed_loop import Loop, casadi_controller, graphmpc_controller, run_interleaved
from schemas.load import load_problem
from schemas.problem import Problem

MODES = {
    "GN realtime": {"type": "gauss_newton", "mode": "realtime"},
    "GN converge": {"type": "gauss_newton", "mode": "converge"},
    "LM realtime": {"type": "levenberg_marquardt", "mode": "realtime"},
    "LM converge": {"type": "levenberg_marquardt", "mode": "converge"},
}


def with_solver(problem: Problem, settings: dict) -> Problem:
    """`problem` with its solver's type and mode replaced (every other setting kept)."""
    data = problem.model_dump()
    data["solver"].update(settings)
    return Problem.model_validate(data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file", nargs="?", default="problems/circle.yaml")
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--prepare", action="store_true", help="real-time iteration (feedback)")
    args = ap.parse_args(argv)
    problem = load_problem(args.file)
    loops = [
        Loop(p, graphmpc_controller(p, prepare=args.prepare), name)
        for name, p in ((n, with_solver(problem, s)) for n, s in MODES.items())
    ]
    loops.append(Loop(problem, casadi_controller(problem), "IPOPT"))
    runs = run_interleaved(loops, args.ticks)
    base = float(np.median([t.ms for t in runs[0].ticks]))
    print(f"{problem.name}, {args.ticks} ticks{', --prepare' if args.prepare else ''}")
    print(
        f"  {'solver':<12} {'median ms':>9} {'p99 ms':>7} {'/GN med':>7} {'p99/GN':>7}"
        f" {'iters':>5} {'rmse':>7} {'clear m':>7} {'failed':>6}"
    )
    for r in runs:
        s = r.summary(False)
        ms = s["tick_ms"]
        clear = s["min_clearance_m"]
        print(
            f"  {r.name:<12} {ms['median']:9.3f} {ms['p99']:7.3f} {ms['median'] / base:7.2f}"
            f" {ms['p99'] / base:7.2f} {s['iterations']['median']:5.0f}"
            f" {s['tracking_rmse_m']:7.3f} {clear if clear is None else round(clear, 3)!s:>7}"
            f" {s['failed_ticks']:6d}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
