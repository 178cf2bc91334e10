"""graphmpc solve FILE: one solve from the problem's initial state (or --state), printed.

A state file is JSON keyed by component in wire form, e.g. for the quadrotor
`{"R": [1, 0, 0, 0], "p": [2, 0, 1], "v": [0, 1.5, 0]}`. Exit 0 for a usable solve (ok,
converged, max_iterations, deadline), 1 for any other status (invalid_state, diverged,
constraint_violation: the message names why), 2 for a file that cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys

HELP = "solve once from the problem's initial state; --json prints the Solution"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="problem YAML")
    p.add_argument("--t", type=float, default=0.0, help="time of the solve, s (default 0)")
    p.add_argument(
        "--state",
        help='JSON file with the state, keyed by component in wire form, e.g. {"R": [1, 0, 0, '
        '0], "p": [2, 0, 1], "v": [0, 1.5, 0]} (default: the problem\'s initial_state)',
    )
    p.add_argument("--json", action="store_true", help="print the whole Solution as JSON")


def main(args: argparse.Namespace) -> int:
    from schemas.load import ProblemError, load_problem
    from schemas.messages import OK_STATUSES
    from service.errors import InputError
    from service.solver import Solver

    try:
        problem = load_problem(args.file)
    except ProblemError as e:
        print(e, file=sys.stderr)
        return 2
    state = problem.initial_state
    source = args.state or f"{args.file}: initial_state"
    if args.state:
        try:
            with open(args.state) as f:
                state = json.load(f)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            print(f"{args.state}: {e}", file=sys.stderr)
            return 2
    try:
        solution = Solver(problem).solve(state, args.t)
    except InputError as e:
        print(f"{source}: {e}", file=sys.stderr)
        return 2
    except (ValueError, TypeError) as e:  # e.g. a string where a number belongs
        print(f"{source}: state: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(solution.model_dump_json(indent=2))
    else:
        head = (
            f"{problem.name}: status {solution.status}, {solution.iterations} iterations, "
            f"{solution.solve_ms:.2f} ms"
        )
        if solution.cost is not None:
            head += f", cost {solution.cost:.4g}"
        print(head)
        if solution.controls:
            u0 = ", ".join(
                f"{k}={[round(x, 4) for x in v]}" for k, v in solution.controls[0].items()
            )
            print(f"u0: {u0}")
        if solution.message:
            print(f"message: {solution.message}")
    return 0 if solution.status in OK_STATUSES else 1
