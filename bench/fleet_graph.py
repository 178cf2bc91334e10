"""The centralised comparison as one gtsam factor graph that is not a chain (issue 25): every
rover's own compiled chain (its problem file, its variables' keys apart) and, for each pair of
rovers and each step, a barrier factor between the two rovers' poses and controls, solved by
gtsam's Gauss-Newton over the whole graph (its general elimination, COLAMD's ordering).

    python -m bench.fleet_graph [--duration 14] [--iterations 3]

Each rover is problems/fleet/rover_{a,b,c,d}.yaml without its `neighbours:` and with soft control
bounds: gtsam's optimiser holds no multipliers, so every row is weighed (the joint problem of
bench/fleet_joint.py, one state of all four, holds them hard through the augmented Lagrangian).
A pair's barrier is the rovers' own: h = 1/d_s - 1/|p_a - p_b| (d_s = 2 radius + margin), the
continuous CBF condition dh/dt + alpha h >= 0 with dh/dt along both rovers' body velocity (the
unicycle's R(theta) [v, 0]), a hinge weighed by the neighbours' sigma, its Jacobian by CasADi
with respect to each pose's tangent (the retraction gtsam's Pose2 uses, SE2.sym_retract_data) and
each rover's controls. Per tick: each rover's reference, x_0 and warm start set by its own
solver's pieces, one Gauss-Newton of `iterations` over the merged graph, u_0 of each flown.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import casadi as ca
import gtsam
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "problems" / "fleet" / f"rover_{n}.yaml" for n in "abcd"]
KEYS_APART = 1_000_000  # rover i's variables: symbol indices from i * KEYS_APART


def rover_yaml(path: Path) -> str:
    """The rover's file without `neighbours:`, its control bounds soft."""
    data = yaml.safe_load(path.read_text())
    data.pop("neighbours", None)
    for f in data["factors"]:
        if f["type"] == "control_bounds":
            f["hard"] = False
    return yaml.safe_dump(data, sort_keys=False)


def pair_barrier(safe: float, alpha: float, sigma: float) -> ca.Function:
    """(pose_a, u_a, pose_b, u_b, delta_a, delta_b) -> (the hinge row at pose ⊞ delta, its
    Jacobian [delta_a, u_a, delta_b, u_b], 1 x 10): SE2 poses as their columns [x, y, theta],
    u = [v, w]; called at delta = 0."""
    from service.manifolds import manifold

    se2 = manifold("SE2")
    xa, xb = ca.SX.sym("xa", 3), ca.SX.sym("xb", 3)
    da, db = ca.SX.sym("da", 3), ca.SX.sym("db", 3)
    ua, ub = ca.SX.sym("ua", 2), ca.SX.sym("ub", 2)
    pa, pb = se2.sym_retract_data(xa, da), se2.sym_retract_data(xb, db)
    diff = pa[:2] - pb[:2]
    dist = ca.sqrt(ca.dot(diff, diff))
    h = 1.0 / safe - 1.0 / dist
    va = ua[0] * ca.vertcat(ca.cos(pa[2]), ca.sin(pa[2]))
    vb = ub[0] * ca.vertcat(ca.cos(pb[2]), ca.sin(pb[2]))
    hdot = ca.dot(diff, va - vb) / dist**3  # d/dt of -1/|diff| = diff . (va - vb) / |diff|^3
    condition = hdot + alpha * h
    row = ca.fmax(-condition, 0.0) / sigma
    tangent = ca.vertcat(da, ua, db, ub)
    jac = ca.jacobian(row, tangent)  # evaluated at da = db = 0: at the poses themselves
    return ca.Function("pair_barrier", [xa, ua, xb, ub, da, db], [row, jac])


def _pair_factor(fn: ca.Function, keys: list[int]) -> gtsam.CustomFactor:
    pa, ua, pb, ub = keys

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        a, b = values.atPose2(pa), values.atPose2(pb)
        xa, xb = [a.x(), a.y(), a.theta()], [b.x(), b.y(), b.theta()]
        row, jac = fn(xa, values.atVector(ua), xb, values.atVector(ub), [0.0] * 3, [0.0] * 3)
        J = np.asarray(jac, dtype=float)
        if H is not None:
            H[0], H[1], H[2], H[3] = J[:, 0:3], J[:, 3:5], J[:, 5:8], J[:, 8:10]
        return np.asarray(row, dtype=float).reshape(1)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), keys, error)


def run(duration: float, iterations: int) -> dict:
    from bench.fleet_joint import arrivals
    from schemas.load import parse_problem
    from service import parameters
    from service.fleet.run import FleetRecord
    from service.sim.model_plant import Plant
    from service.solver import Solver
    from service.wire import parse_state

    texts = [rover_yaml(f) for f in FILES]
    problems = [parse_problem(t, str(f)) for t, f in zip(texts, FILES, strict=True)]
    nb = yaml.safe_load(FILES[0].read_text())["neighbours"]
    safe = 2 * nb["radius"] + nb["margin"]
    t0 = time.perf_counter()
    solvers = [Solver(p, keys_from=i * KEYS_APART) for i, p in enumerate(problems)]
    fn = pair_barrier(safe, nb["alpha"], nb["sigma"])
    graph = gtsam.NonlinearFactorGraph()
    for s in solvers:
        graph.push_back(s.compiled.graph)
    N, dt = problems[0].horizon.steps, problems[0].horizon.dt
    pairs = list(itertools.combinations(range(len(solvers)), 2))
    for a, b in pairs:
        ca_, cb = solvers[a].compiled, solvers[b].compiled
        for k in range(N):
            keys = [ca_.state_keys[k]["pose"], ca_.control_keys[k]]
            keys += [cb.state_keys[k]["pose"], cb.control_keys[k]]
            graph.add(_pair_factor(fn, keys))
    build_s = time.perf_counter() - t0
    plants = [Plant(p) for p in problems]
    names = [p.name for p in problems]
    goals = [np.asarray(yaml.safe_load(f.read_text())["reference"]["end"]) for f in FILES]
    record = FleetRecord(names, 2 * nb["radius"])  # distances, contacts, arrivals
    ms: list[float] = []
    errors: list[float] = []
    params = gtsam.GaussNewtonParams()
    params.setMaxIterations(iterations)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    t = 0.0
    for _ in range(round(duration / dt)):
        start = time.perf_counter()
        initial = gtsam.Values()
        for s, plant in zip(solvers, plants, strict=True):
            x0 = parse_state(s.problem, plant.state())
            ref = s.reference.window_arrays(t, dt, N + 1)
            refu = s.reference.controls_array(ref, N + 1, dt)
            parameters.set_times(s.program, s.problem, s.reference, t)
            parameters.set_targets(s.program, s.manifolds, x0, ref, refu)
            _, (columns, U) = s._initial_values(x0, t, refu)
            initial.insert(s.compiled.values_from(columns, U))
        result = gtsam.GaussNewtonOptimizer(graph, initial, params).optimize()
        ms.append((time.perf_counter() - start) * 1e3)
        errors.append(graph.error(result))
        for s, plant in zip(solvers, plants, strict=True):
            c = s.compiled
            c.prepare(result)  # the kernel at this rover's part: its warm start for the next tick
            cols = {
                comp: col.copy()
                for comp, col in zip(s.problem.state, s.program.columns, strict=True)
            }
            s._previous = (t, cols, s.program.controls.copy())
            plant.step(result.atVector(c.control_keys[0]), dt)
        t += dt
        record.observe(t, [np.asarray(p.state()["pose"][:2]) for p in plants], goals)
    a = np.asarray(ms)
    return {
        "factors": graph.size(),
        "pair_factors": len(pairs) * N,
        "build_s": round(build_s, 2),
        **arrivals(record),
        "solve_ms_median": float(np.median(a)),
        "solve_ms_p99": float(np.percentile(a, 99)),
        "final_error_median": float(np.median(errors)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=14.0, help="simulated s")
    p.add_argument("--iterations", type=int, default=3, help="Gauss-Newton iterations a tick")
    args = p.parse_args(argv)
    print(json.dumps(run(args.duration, args.iterations), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
