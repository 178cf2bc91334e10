"""graphmpc report: the paper's figures (Fig. 5, 6, 8, 10, timing, expression models) as PNGs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "run the paper's scenarios in closed loop and write PNG figures plus report.md"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        default="docs",
        metavar="DIR",
        help="output directory: DIR/report.md and DIR/figures/*.png (default docs)",
    )
    p.add_argument(
        "--quick", action="store_true", help="short runs and fewer sweep points (about two minutes)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--only",
        action="append",
        metavar="FIGURE",
        help="make only this figure (fig5_static, fig6_moving, fig8_multi, fig10_figure_eight, "
        "timing, models, fleet); repeatable",
    )


def main(args: argparse.Namespace) -> int:
    from bench.report.build import build
    from bench.report.runs import Config

    try:
        path = build(
            Path(args.out), Config(quick=args.quick), progress=not args.no_progress, only=args.only
        )
    except ValueError as e:
        print(f"graphmpc report: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path} and {path.parent / 'figures'}/*.png")
    return 0
