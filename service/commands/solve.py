"""graphmpc solve FILE: one solve from the problem's initial state (or --state), printed."""

from __future__ import annotations

import argparse
import json
import sys

HELP = "solve once from the problem's initial state; --json prints the Solution"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="problem YAML")
    p.add_argument("--t", type=float, default=0.0, help="time of the solve, s (default 0)")
    p.add_argument("--state", help="JSON file with the state (default: the problem's initial)")
    p.add_argument("--json", action="store_true", help="print the whole Solution as JSON")


def main(args: argparse.Namespace) -> int:
    from schemas.load import ProblemError, load_problem
    from service.errors import InputError
    from service.solver import Solver

    try:
        problem = load_problem(args.file)
    except ProblemError as e:
        print(e, file=sys.stderr)
        return 2
    state = problem.initial_state
    if args.state:
        try:
            with open(args.state) as f:
                state = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            print(f"{args.state}: {e}", file=sys.stderr)
            return 2
    try:
        solution = Solver(problem).solve(state, args.t)
    except InputError as e:
        print(f"{args.state}: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(solution.model_dump_json(indent=2))
    else:
        u0 = ", ".join(f"{k}={[round(x, 4) for x in v]}" for k, v in solution.controls[0].items())
        print(
            f"{problem.name}: status {solution.status}, {solution.iterations} iterations, "
            f"{solution.solve_ms:.2f} ms, cost {solution.cost:.4g}\nu0: {u0}"
        )
    return 0 if solution.status in ("ok", "converged", "max_iterations", "deadline") else 1
