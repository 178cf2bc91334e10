"""`graphmpc <command>`: each command lives in service/commands/<command>.py.

A command module defines `HELP`, `add_arguments(parser)` and `main(args) -> int`, and imports
its heavy dependencies inside `main`, so `graphmpc check` does not pay for viser or zenoh.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = (
    "check",
    "solve",
    "schema",
    "bench",
    "serve",
    "router",
    "sim",
    "run",
    "dashboard",
    "report",
    "certs",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="graphmpc", description="Declarative on-manifold MPC on GTSAM factor graphs."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"service.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"service.commands.{name}":
                raise
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_main=mod.main)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        code = args._main(args)
    except KeyboardInterrupt:
        code = 130
    sys.exit(code or 0)


if __name__ == "__main__":
    main()
