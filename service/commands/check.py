"""graphmpc check FILE...: validate and compile problem files, one line per error, exit 2 on any.

A valid file is also compiled into its native kernel (cached by content hash), and the line says
how long that took and how large the kernel is. A valid file is also linted (service/lint.py):
an initial state or reference path outside the geofence or inside an obstacle's safety radius, or
a control reference outside its bounds, is a `FILE: warning: field: ...` line on stderr; the exit
code stays 0 unless `--strict`, which makes any warning exit 2.
"""

from __future__ import annotations

import argparse
import sys

HELP = (
    "validate, lint and compile problem files (exit 0, or 2 with one line per error; "
    "warnings on stderr)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", help="problem YAML files")
    p.add_argument(
        "--no-compile", action="store_true", help="validate only; do not build the kernels"
    )
    p.add_argument("--strict", action="store_true", help="exit 2 when there is any warning")


def main(args: argparse.Namespace) -> int:
    from schemas.load import ProblemError, load_problem
    from service.lint import lint

    failed = warned = False
    for path in args.files:
        try:
            problem = load_problem(path)
        except ProblemError as e:
            failed = True
            print(e, file=sys.stderr)
            continue
        warnings = lint(problem)
        for w in warnings:
            print(f"{path}: warning: {w}", file=sys.stderr)
        warned = warned or bool(warnings)
        line = f"{path}: ok ({problem.name}, model {problem.model.type})"
        if warnings:
            line += f", {len(warnings)} warning{'s' if len(warnings) > 1 else ''}"
        if not args.no_compile:
            from service.compiler.program import Program

            try:
                program = Program(problem)
            except Exception as e:  # a problem that validates but cannot compile is our bug
                failed = True
                print(f"{path}: compile: {type(e).__name__}: {e}", file=sys.stderr)
                continue
            lib = program.library
            fast = lib.level
            lib.wait()  # the optimised build too: the cache is what `check` warms
            size = f"{lib.size_bytes / 1024:.0f} KiB" if lib.size_bytes else "no native code"
            cached = ", cached" if lib.cache_hit else ""
            line += (
                f"; {len(program.families)} families compiled in "
                f"{program.compile_seconds:.2f} s ({lib.backend} kernel, {size}{cached})"
            )
            if lib.level != fast:  # a fast start: usable at once, then optimised
                line += f", usable at {fast}, then {lib.level} in {lib.optimise_seconds:.2f} s"
        print(line)
    return 2 if failed or (warned and args.strict) else 0
