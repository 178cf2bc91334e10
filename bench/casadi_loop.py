"""Closed-loop timing of the CasADi + IPOPT baseline (bench/casadi_baseline.py) against the
bench's plant: `python -m bench.casadi_loop problems/circle.yaml --ticks 200`.

Apart from the baseline so that the baseline (which bench/closed_loop.py's controllers use) does
not import the closed loop back.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.casadi_baseline import CasadiMpc
from bench.closed_loop import run
from schemas.load import load_problem


def closed_loop(mpc: CasadiMpc, ticks: int, plant_options: dict | None = None) -> dict[str, object]:
    """Run `ticks` receding-horizon steps against the bench's plant (bench.plant: RKMK4 of the
    model's continuous dynamics)."""
    ipopt_ms: list[float] = []

    def control(state: dict, t: float):
        res = mpc.solve(state, t)
        ipopt_ms.append(res.ipopt_ms)
        u = np.asarray(res.controls[0], float) if res.ok else None
        return u, int(res.iterations), str(res.status)

    r = run(mpc.problem, control, "casadi", ticks, plant_options=plant_options)
    summary = r.summary(trajectory=False)
    iters = [t.iterations for t in r.ticks]
    statuses: dict[str, int] = {}
    for t in r.ticks:
        statuses[t.status] = statuses.get(t.status, 0) + 1
    return {
        "ticks": len(r.ticks),
        "median_ms": summary["tick_ms"]["median"],
        "p99_ms": summary["tick_ms"]["p99"],
        "median_ipopt_ms": float(np.median(ipopt_ms)),
        "median_iterations": float(np.median(iters)),
        "mean_iterations": float(np.mean(iters)),
        "max_iterations": int(np.max(iters)),
        "tracking": summary["tracking"],
        "rmse_m": summary["tracking_rmse_m"],
        "min_clearance_m": summary["min_clearance_m"],
        "statuses": statuses,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="closed-loop timing of the CasADi/IPOPT baseline")
    ap.add_argument("problem", nargs="?", default="problems/circle.yaml")
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--jit", action="store_true", help="compile the NLP functions with gcc")
    ap.add_argument("--no-dual-warm-start", action="store_true")
    ap.add_argument("--soft-barriers", action="store_true")
    ap.add_argument("--linear-solver", default="mumps")
    args = ap.parse_args(argv)
    problem = load_problem(args.problem)
    t0 = time.perf_counter()
    mpc = CasadiMpc(
        problem,
        jit=args.jit,
        dual_warm_start=not args.no_dual_warm_start,
        linear_solver=args.linear_solver,
        soft_barriers=args.soft_barriers,
    )
    build_s = time.perf_counter() - t0
    out = closed_loop(mpc, args.ticks)
    print(f"build {build_s:.2f} s; variables {mpc.n_w}, constraints {mpc.n_g}")
    for k, v in out.items():
        print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
