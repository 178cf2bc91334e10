"""The centralised comparison (issue 25): the 4-rover swap as ONE problem, every rover's pose a
state component of one joint factor graph, the pairwise barriers factors between them, solved
closed loop in one process, against the same rovers deciding alone through their plans.

    python -m bench.fleet_joint [--linear-solver gtsam] [--duration 14]

The joint problem is generated from problems/fleet/rover_{a,b,c,d}.yaml, as close to them as the
problem file allows: the same unicycle per rover, controls, bounds and weights; each rover's
line as an `expression` factor on its pose (position and heading, sigma as its reference factor,
and its terminal one at step N); each pair's distance CBF as a `barrier` factor with the same h
(1/d_s - 1/|p_i - p_j|, eq. 19), alpha and sigma as the rovers' `neighbours:`. The graph is a
chain in time (all rovers in one stage): `--linear-solver gtsam` solves each step with gtsam's
general elimination of the whole graph instead of the Riccati recursion.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "problems" / "fleet" / f"rover_{n}.yaml" for n in "abcd"]


def joint_yaml(linear_solver: str = "auto") -> str:
    """The four rovers as one problem file (see the module docstring)."""
    rovers = [yaml.safe_load(f.read_text()) for f in FILES]
    first = rovers[0]
    nb = first["neighbours"]
    safe = nb["radius"] + nb["radius"] + nb["margin"]
    state, controls, dynamics, factors, x0 = {}, {}, {}, [{"type": "dynamics"}], {}
    rate_sigma, ref_sigma = [], []
    for r in rovers:
        tag = r["name"][-1]
        pose = f"pose_{tag}"
        state[pose] = "SE2"
        v, w = f"v_{tag}", f"w_{tag}"
        controls[v], controls[w] = r["controls"]["v"], r["controls"]["w"]
        dynamics[pose] = f"[{v}, 0, {w}]"
        x0[pose] = r["initial_state"]["pose"]
        ref = r["reference"]
        (sx, sy), (ex, ey), speed = ref["start"], ref["end"], ref["speed"]
        length = math.hypot(ex - sx, ey - sy)
        ux, uy, T = (ex - sx) / length, (ey - sy) / length, length / speed
        heading = math.atan2(uy, ux)
        line = (
            f"[{pose}.x - ({sx} + {ux * speed} * min(t, {T})), "
            f"{pose}.y - ({sy} + {uy * speed} * min(t, {T})), "
            f"wrap({pose}.theta - {heading})]"
        )
        sig = next(f for f in r["factors"] if f["type"] == "reference")["sigma"]["pose"]
        term = next(f for f in r["factors"] if f["type"] == "terminal")["sigma"]["pose"]
        factors.append({"type": "expression", "name": f"line_{tag}", "residual": line,
                        "sigma": sig})  # fmt: skip
        factors.append({"type": "expression", "name": f"end_{tag}", "residual": line,
                        "sigma": term, "steps": "terminal"})  # fmt: skip
        ref_sigma += next(f for f in r["factors"] if f["type"] == "control_reference")["sigma"]
        rate_sigma += next(f for f in r["factors"] if f["type"] == "control_rate")["sigma"]
    bounds = next(f for f in first["factors"] if f["type"] == "control_bounds")
    factors += [
        {"type": "control_reference", "sigma": ref_sigma},
        {"type": "control_rate", "sigma": rate_sigma},
        {"type": "control_bounds", "sigma": 0.002, "hard": bounds.get("hard", False)},
    ]
    for a, b in itertools.combinations([r["name"][-1] for r in rovers], 2):
        h = f"{1.0 / safe} - 1 / norm(pose_{a}.t - pose_{b}.t)"
        factors.append({"type": "barrier", "name": f"pair_{a}{b}", "h": h, "alpha": nb["alpha"],
                        "sigma": nb["sigma"], "hard": nb.get("hard", False)})  # fmt: skip
    problem = {
        "name": "fleet_joint",
        "description": "The 4-rover swap as one joint problem (bench/fleet_joint.py).",
        "model": {
            "type": "expression",
            "position": "pose_a",
            "dynamics": dynamics,
            "integrator": "rk4",
        },  # fmt: skip
        "state": state,
        "controls": controls,
        "horizon": first["horizon"],
        "reference": {"type": "hover", "position": [0.0, 0.0]},  # unused: lines are factors
        "factors": factors,
        "initial_state": x0,
        "solver": {**first["solver"], "linear_solver": linear_solver},
    }
    return yaml.safe_dump(problem, sort_keys=False)


def run(linear_solver: str, duration: float) -> dict:
    from schemas.load import parse_problem
    from service.fleet.run import FleetRecord
    from service.sim.model_plant import Plant
    from service.solver import Solver

    problem = parse_problem(joint_yaml(linear_solver), "fleet_joint")
    t0 = time.perf_counter()
    solver = Solver(problem)
    compile_s = time.perf_counter() - t0
    plant = Plant(problem)
    dt = problem.horizon.dt
    names = list(problem.state)
    goals = [np.asarray(yaml.safe_load(f.read_text())["reference"]["end"]) for f in FILES]
    contact = 2 * yaml.safe_load(FILES[0].read_text())["neighbours"]["radius"]
    record = FleetRecord(names, contact)  # distances, contacts, arrivals
    ms, statuses = [], {}
    t = 0.0
    for _ in range(round(duration / dt)):
        start = time.perf_counter()
        sol = solver.solve(plant.state(), t)
        ms.append((time.perf_counter() - start) * 1e3)
        statuses[sol.status] = statuses.get(sol.status, 0) + 1
        u = np.concatenate([np.ravel(sol.controls[0][c]) for c in problem.controls])
        plant.step(u, dt)
        t += dt
        record.observe(t, [np.asarray(plant.state()[n][:2]) for n in names], goals)
    a = np.asarray(ms)
    return {
        "linear_solver": linear_solver,
        "chain": solver.program.chain_reason is None,
        "compile_s": round(compile_s, 2),
        **arrivals(record),
        "solve_ms_median": float(np.median(a)),
        "solve_ms_p99": float(np.percentile(a, 99)),
        "statuses": statuses,
    }


def arrivals(record) -> dict:  # noqa: ANN001 - a service.fleet.run.FleetRecord
    """A closed loop's closest approach, contacts and arrival times (to the ms), as measured."""
    return {
        "min_distance_m": record.min_distance_m,
        "contacts": record.contacts,
        "arrived_t": {n: None if a is None else round(a, 3) for n, a in record.arrived_t.items()},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--linear-solver", choices=("auto", "chain", "gtsam"), default="auto")
    p.add_argument("--duration", type=float, default=14.0, help="simulated s")
    p.add_argument("--print-yaml", action="store_true", help="print the joint problem and stop")
    args = p.parse_args(argv)
    if args.print_yaml:
        print(joint_yaml(args.linear_solver))
        return 0
    print(json.dumps(run(args.linear_solver, args.duration), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
