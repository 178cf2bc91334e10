"""graphmpc check FILE...: validate problem files, one line per error, exit 2 on any."""

from __future__ import annotations

import argparse
import sys

HELP = "validate problem files (exit 0, or 2 with one line per error)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", help="problem YAML files")
    p.add_argument("--compile", action="store_true", help="also compile each into a factor graph")


def main(args: argparse.Namespace) -> int:
    from schemas.load import ProblemError, load_problem

    failed = False
    for path in args.files:
        try:
            problem = load_problem(path)
            if args.compile:
                from service.graph import compile_problem

                compile_problem(problem)
        except ProblemError as e:
            failed = True
            print(e, file=sys.stderr)
            continue
        print(f"{path}: ok ({problem.name}, model {problem.model.type})")
    return 2 if failed else 0
