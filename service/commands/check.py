"""graphmpc check FILE...: validate and compile problem files, one line per error, exit 2 on any.

A valid file is also compiled into its native kernel (cached by content hash), and the line says
how long that took and how large the kernel is.
"""

from __future__ import annotations

import argparse
import sys

HELP = "validate and compile problem files (exit 0, or 2 with one line per error)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", help="problem YAML files")
    p.add_argument(
        "--no-compile", action="store_true", help="validate only; do not build the kernels"
    )


def main(args: argparse.Namespace) -> int:
    from schemas.load import ProblemError, load_problem

    failed = False
    for path in args.files:
        try:
            problem = load_problem(path)
        except ProblemError as e:
            failed = True
            print(e, file=sys.stderr)
            continue
        line = f"{path}: ok ({problem.name}, model {problem.model.type})"
        if not args.no_compile:
            from service.compiler.program import Program

            try:
                program = Program(problem)
            except Exception as e:  # a problem that validates but cannot compile is our bug
                failed = True
                print(f"{path}: compile: {type(e).__name__}: {e}", file=sys.stderr)
                continue
            lib = program.library
            size = f"{lib.size_bytes / 1024:.0f} KiB" if lib.size_bytes else "no native code"
            cached = ", cached" if lib.cache_hit else ""
            line += (
                f"; {len(program.families)} families compiled in "
                f"{program.compile_seconds:.2f} s ({lib.backend} kernel, {size}{cached})"
            )
        print(line)
    return 2 if failed else 0
