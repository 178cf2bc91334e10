"""graphmpc bench FILE: closed-loop timing and tracking, optionally against CasADi+IPOPT."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

HELP = "closed-loop benchmark: tick time (median, p95, p99), tracking RMSE, clearance"

# The plant (bench/plant.py) integrates the problem's own continuous dynamics (RKMK4 on the
# manifold) for any model; --rate-lag and --wind are defined for any model too (see there).


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="problem YAML")
    p.add_argument("--ticks", type=int, default=200, help="closed-loop ticks (default 200)")
    p.add_argument(
        "--baseline",
        action="append",
        choices=["casadi", "dfbc", "acados", "acados-sqp"],
        help="also run CasADi+IPOPT NMPC (casadi), the differential-flatness controller (dfbc), "
        "acados SQP-RTI (acados) or full SQP (acados-sqp; `make acados` installs it); repeatable",
    )
    p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    p.add_argument(
        "--sweep",
        metavar="NAME=V1,V2,..",
        help="repeat over horizon=10,20,40 (steps N), obstacles=0,1,4,16 (spheres beside the "
        "path) or iterations=1,2,3 (realtime iterations per tick)",
    )
    p.add_argument(
        "--rate-lag",
        type=float,
        metavar="TAU",
        help="plant actuator lag time constant, s, on the rate controls (a rotation's velocity, "
        "e.g. the quadrotor's omega), else on every control (default: controls act at once)",
    )
    p.add_argument(
        "--wind",
        type=float,
        nargs="+",
        metavar="W",
        help="wind or current, m/s ENU, one number per position dimension (2 or 3): a velocity "
        "state's derivative sees the air-relative velocity (p: v); a kinematic model (a rover's "
        "or boat's body twist) is carried along (any model with a position)",
    )
    p.add_argument(
        "--plant",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a model parameter in the plant only (the solver keeps the file's), e.g. "
        "m=12 or current=0.3,0; repeatable",
    )
    p.add_argument(
        "--hard",
        action="store_true",
        help="also run graphmpc with every barrier (cbf, vcbf, geofence, barrier, inequality) "
        "and the control bounds hard: true (graphmpc-hard), beside soft mode",
    )
    p.add_argument(
        "--barrier-sigma",
        type=float,
        metavar="SIGMA",
        help="replace every barrier's sigma (soft: its weight; hard: no effect on the plan)",
    )
    p.add_argument(
        "--prepare",
        action="store_true",
        help="real-time iteration: graphmpc prepares each next tick after replying (untimed, "
        "reported as prepare ms), so the tick time is the feedback phase alone",
    )
    p.add_argument(
        "--zenoh",
        action="store_true",
        help="Zenoh round trip instead: with one client, per detail level, interleaved with a "
        "bare queryable, and the service's per-stage profile (bench/zenoh_roundtrip.py)",
    )
    p.add_argument("--clients", type=int, default=4, help="concurrent clients with --zenoh")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--profile",
        action="store_true",
        help="print the median of each phase of a graphmpc tick (kernel, linearize, ...)",
    )


def _one(problem, args, label: str) -> dict:
    from tqdm import tqdm

    from bench.closed_loop import CONTROLLERS, Loop
    from service.lint import safety_radii

    names = ["graphmpc"] + (["graphmpc-hard"] if args.hard else [])
    names += list(dict.fromkeys(args.baseline or []))
    bar = tqdm(total=args.ticks, file=sys.stderr, disable=args.no_progress, leave=False)
    out: dict = {"problem": problem.name, "ticks": args.ticks}
    radii = safety_radii(problem)
    margins = [radii[o.name] - o.radius for o in problem.obstacles if o.name in radii]
    if margins:  # what the clearance is judged against
        out["margin_m"] = min(margins)
    plant = {}
    if args.rate_lag:
        plant["rate_time_constant"] = args.rate_lag
    if args.wind:
        plant["wind"] = list(args.wind)
    if getattr(args, "plant", None):
        from bench.plant import parse_parameter

        plant["parameters"] = dict(parse_parameter(text) for text in args.plant)
    if plant:
        out["plant"] = plant
    profiles: dict[str, list[dict]] = {n: [] for n in names}
    prepare = getattr(args, "prepare", False)

    made: dict = {}  # the baselines' controllers, for what they measure themselves

    def controller(name: str):
        if name.startswith("graphmpc"):
            return CONTROLLERS[name](problem, profiles[name] if args.profile else None, prepare)
        made[name] = CONTROLLERS[name](problem)
        return made[name]

    if args.hard:
        # soft and hard graphmpc tick by tick in turn: their ratio is measured under the same
        # load (one after the other, two runs on the shared machine gave 1.33 and 1.54)
        bar.set_description(f"{label} graphmpc, graphmpc-hard")
        pair = [Loop(problem, controller(n), n, plant) for n in names[:2]]
        for i in range(args.ticks):
            for loop in pair:
                loop.tick(i)
            bar.update()
        for n, loop in zip(names[:2], pair, strict=True):
            out[n] = _summary(loop)
    for name in names[2 if args.hard else 0 :]:
        bar.reset(total=args.ticks)  # one bar of --ticks per controller
        bar.set_description(f"{label} {name}")
        loop = Loop(problem, controller(name), name, plant)
        for i in range(args.ticks):
            loop.tick(i)
            bar.update()
        out[name] = _summary(loop)
    for name, profile in profiles.items():
        if profile:
            out[name]["profile_ms"] = {
                k: float(np.median([p[k] for p in profile])) for k in profile[0]
            }
    for name, ctl in made.items():  # acados' own solve time, inside the wall-clock tick
        if getattr(ctl, "solver_ms", None):
            ms = np.asarray(ctl.solver_ms)
            out[name]["solver_ms"] = {
                "median": float(np.median(ms)),
                "p99": float(np.percentile(ms, 99)),
            }
    out["tracking"] = out["graphmpc"]["tracking"]
    bar.close()
    if "graphmpc-hard" in out:
        g, h = out["graphmpc"]["tick_ms"], out["graphmpc-hard"]["tick_ms"]
        out.setdefault("ratios", {})["hard_median_vs_soft_median"] = h["median"] / g["median"]
    if "casadi" in out:
        g, c = out["graphmpc"]["tick_ms"], out["casadi"]["tick_ms"]
        out.setdefault("ratios", {}).update(
            {
                "median_vs_casadi_median": g["median"] / c["median"],
                "p99_vs_casadi_median": g["p99"] / c["median"],
            }
        )
    for peer in ("acados", "acados-sqp"):
        if peer in out:
            g, a = out["graphmpc"]["tick_ms"], out[peer]["tick_ms"]
            out.setdefault("ratios", {})[f"median_vs_{peer}_median"] = g["median"] / a["median"]
    return out


def _summary(loop) -> dict:  # noqa: ANN001 - a bench.closed_loop.Loop
    """The run's summary with the plant's actuator count: commands clipped into the bounds."""
    out = loop.result.summary()
    out["clipped_ticks"] = loop.plant.clipped
    return out


def _sci(x: float | None) -> str:
    return "-" if x is None or x != x else f"{x:.1e}"


def _num(x: float | None) -> str:
    return "-" if x is None or x != x else f"{x:.3f}"


def _print(result: dict, label: str = "") -> None:
    head = f"{result['problem']}{' ' + label if label else ''}, {result['ticks']} ticks"
    print(head)
    print(
        f"  {'controller':<13} {'median ms':>10} {'p95 ms':>8} {'p99 ms':>8} {'iters':>6} "
        f"{'rmse':>8} {'clear m':>8} {'-margin':>8} {'failed':>6} {'cv':>4} {'viol':>9} "
        f"{'u viol':>9} {'defect':>9} {'clipped':>7}"
    )
    margin = result.get("margin_m")
    for name in ("graphmpc", "graphmpc-hard", "casadi", "dfbc", "acados", "acados-sqp"):
        if name not in result:
            continue
        r = result[name]
        t = r["tick_ms"]
        rmse = _num(r["tracking_rmse_m"])
        clear = _num(r["min_clearance_m"])  # "-": no obstacles
        gap = None
        if r["min_clearance_m"] is not None and margin is not None:
            gap = r["min_clearance_m"] - margin
        print(
            f"  {name:<13} {t['median']:>10.3f} {t['p95']:>8.3f} {t['p99']:>8.3f} "
            f"{r['iterations']['median']:>6.0f} {rmse:>8} {clear:>8} {_num(gap):>8} "
            f"{r['failed_ticks']:>6} {r.get('constraint_violation_ticks', 0):>4} "
            f"{_sci(r.get('max_first_step_barrier_violation')):>9} "
            f"{_sci(r.get('max_control_bound_violation')):>9} "
            f"{_sci(r.get('max_dynamics_defect')):>9} {r.get('clipped_ticks', 0):>7}"
        )
    unit = {"attitude": "rad, rotation angle", "setpoint": "|x ⊟ x_ref|"}
    kind = result.get("tracking", "position")
    print(f"  rmse: {kind} error ({unit.get(kind, 'm')})")
    if margin is not None:
        print(f"  -margin: clear m less the smallest obstacle margin ({margin:g} m)")
    print(
        "  cv: constraint_violation ticks; viol: largest barrier violation at the first step "
        "over all ticks (CBF condition units); u viol: largest control-bound violation of any "
        "plan; defect: largest dynamics defect of any plan (tangent units); clipped: ticks "
        "whose control the plant's actuators clipped into the bounds"
    )
    if "plant" in result:
        print(f"  plant: {result['plant']} (the solver keeps the file's model)")
    for name in ("graphmpc", "graphmpc-hard"):
        if "prepare_ms" in result.get(name, {}):
            q = result[name]["prepare_ms"]
            print(
                f"  {name}: tick = feedback phase; preparation after each reply (untimed above) "
                f"median {q['median']:.3f} ms, p99 {q['p99']:.3f} ms"
            )
    for name in ("graphmpc", "graphmpc-hard"):
        if "profile_ms" in result.get(name, {}):
            parts = ", ".join(f"{k} {v:.3f}" for k, v in result[name]["profile_ms"].items())
            print(f"  {name} median per phase, ms: {parts}")
    if "hard_median_vs_soft_median" in result.get("ratios", {}):
        print(f"  graphmpc-hard median / graphmpc median = "
              f"{result['ratios']['hard_median_vs_soft_median']:.2f}")  # fmt: skip
    if "median_vs_casadi_median" in result.get("ratios", {}):
        q = result["ratios"]
        print(
            f"  graphmpc median / casadi median = {q['median_vs_casadi_median']:.2f}; "
            f"graphmpc p99 / casadi median = {q['p99_vs_casadi_median']:.2f}"
        )
    for peer in ("acados", "acados-sqp"):
        if peer in result:
            q = result[peer].get("solver_ms", {})
            ratio = result["ratios"][f"median_vs_{peer}_median"]
            print(
                f"  graphmpc median / {peer} median = {ratio:.2f}; {peer}'s own solve time "
                f"(inside its tick) median {q.get('median', float('nan')):.3f} ms"
            )


def main(args: argparse.Namespace) -> int:
    from schemas.load import ProblemError, load_problem

    try:
        problem = load_problem(args.file)
    except ProblemError as e:
        print(e, file=sys.stderr)
        return 2
    if args.barrier_sigma is not None:
        from bench.closed_loop import with_barrier_sigma

        if not (args.barrier_sigma > 0 and np.isfinite(args.barrier_sigma)):
            print("--barrier-sigma: expected a positive number", file=sys.stderr)
            return 2
        problem = with_barrier_sigma(problem, args.barrier_sigma)
    if args.zenoh:
        from bench.zenoh_roundtrip import report
        from bench.zenoh_roundtrip import run as zenoh_run

        result = zenoh_run(args.file, args.ticks, args.clients)
        print("\n".join(report(result)))
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result, f, indent=2)
        return 0
    if args.sweep:
        from bench.sweeps import SWEEPS

        name, _, values = args.sweep.partition("=")
        if name not in SWEEPS or not values:
            print(
                "--sweep: expected horizon=..., obstacles=... or iterations=..., "
                f"got {args.sweep!r}",
                file=sys.stderr,
            )
            return 2
        try:
            levels = [int(v) for v in values.split(",")]
        except ValueError:
            print(f"--sweep: values must be integers, got {values!r}", file=sys.stderr)
            return 2
        results = []
        for level in levels:
            variant = SWEEPS[name](problem, level)
            r = _one(variant, args, f"{name}={level}")
            r["sweep"] = {name: level}
            _print(r, f"{name}={level}")
            results.append(r)
        output: object = {"sweep": name, "results": results}
    else:
        try:
            output = _one(problem, args, problem.name)
        except ValueError as e:  # plant options the model cannot take (wind without position)
            print(f"graphmpc bench: {e}", file=sys.stderr)
            return 2
        except NotImplementedError as e:  # a baseline that flies one model only (dfbc)
            print(
                f"graphmpc bench: {e}; problem {problem.name} is model {problem.model.type}: "
                "--baseline casadi runs any model",
                file=sys.stderr,
            )
            return 2
        _print(output)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(output, f, indent=2)
    return 0
