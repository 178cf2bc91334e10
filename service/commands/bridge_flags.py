"""The bridge's failsafe and late-solve flags, declared once for `graphmpc serve` and `run`.

Their defaults are the bridge's own (`service.bridge.machine.Policy`), so a flag, its help text
and what the machine does without it cannot drift apart. Only the failsafe's default differs by
command, deliberately (docs/px4.md): `serve` flies a real vehicle and hovers, `run` the
simulator and holds.
"""

from __future__ import annotations

import argparse
from dataclasses import fields

from service.bridge.policy import FAILSAFES, Policy

_DEFAULTS = {f.name: f.default for f in fields(Policy) if f.name not in ("period_s", "dt")}


# (flag, Policy field, type, metavar, help with {} for the default): each flag's one line, read
# by both functions below, so the flag, its field and its help cannot disagree
_FLAGS = [
    (
        "--telemetry-timeout",
        "telemetry_timeout_s",
        float,
        "S",
        "failsafe when telemetry is older than this (default {} s)",
    ),
    (
        "--max-failures",
        "max_failures",
        int,
        "K",
        "failsafe after K failed or late solves in a row (default {})",
    ),
    (
        "--plan-max-age",
        "plan_max_age_s",
        float,
        "S",
        "a late solve flies the previous plan's control for now while that plan is younger "
        "than S, then a level attitude at hover thrust (default {} s)",
    ),
    (
        "--divergence",
        "divergence_m",
        float,
        "M",
        "failsafe when the measured position is more than M from the plan's prediction for "
        "now (default {} m)",
    ),
]


def add_policy_arguments(group, failsafe: str) -> None:  # noqa: ANN001 - an argparse group
    """--failsafe (default `failsafe`), --telemetry-timeout, --max-failures, --plan-max-age and
    --divergence on `group`."""
    group.add_argument(
        "--failsafe",
        choices=FAILSAFES,
        default=failsafe,
        help=f"what the bridge commands on stale telemetry or failed solves (default {failsafe})",
    )
    for flag, name, kind, metavar, text in _FLAGS:
        default = _DEFAULTS[name]
        group.add_argument(
            flag, type=kind, default=default, metavar=metavar, help=text.format(default)
        )


def policy_arguments(args: argparse.Namespace) -> dict:
    """The flags above as `start_bridge`'s keyword arguments."""
    out = {"failsafe": args.failsafe}
    for flag, name, *_ in _FLAGS:
        out[name] = getattr(args, flag.removeprefix("--").replace("-", "_"))
    return out


def policy_argv(args: argparse.Namespace) -> list[str]:
    """The flags above as command-line arguments: what a fleet hands each vehicle's run."""
    out = ["--failsafe", args.failsafe]
    for flag, *_ in _FLAGS:
        out += [flag, str(getattr(args, flag.removeprefix("--").replace("-", "_")))]
    return out
