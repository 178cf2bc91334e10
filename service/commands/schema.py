"""graphmpc schema [--check]: export JSON Schema of the problem and wire messages."""

from __future__ import annotations

import argparse
import sys

HELP = "export JSON Schema of the problem file and every wire message to schemas/json/"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if a schema file is stale"
    )
    p.add_argument("--dir", help="output folder (default schemas/json in the package)")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from schemas import export

    directory = Path(args.dir) if args.dir else export.JSON_DIR
    if args.check:
        bad = export.stale(directory)
        for name in bad:
            print(f"{directory / name}: stale (run `graphmpc schema`)", file=sys.stderr)
        return 1 if bad else 0
    touched = export.write(directory)
    for name in touched:
        print(f"wrote {directory / name}")
    if not touched:
        print(f"{directory}: up to date")
    return 0
