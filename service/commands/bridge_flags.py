"""The bridge's failsafe and late-solve flags, declared once for `graphmpc serve` and `run`.

Their defaults are the bridge's own (`service.bridge.machine.Policy`), so a flag, its help text
and what the machine does without it cannot drift apart. Only the failsafe's default differs by
command, deliberately (docs/px4.md): `serve` flies a real vehicle and hovers, `run` the
simulator and holds.
"""

from __future__ import annotations

import argparse
from dataclasses import fields

from service.bridge.machine import FAILSAFES, Policy

_DEFAULTS = {f.name: f.default for f in fields(Policy) if f.name not in ("period_s", "dt")}


def add_policy_arguments(group, failsafe: str) -> None:  # noqa: ANN001 - an argparse group
    """--failsafe (default `failsafe`), --telemetry-timeout, --max-failures, --plan-max-age and
    --divergence on `group`."""
    group.add_argument(
        "--failsafe",
        choices=FAILSAFES,
        default=failsafe,
        help=f"what the bridge commands on stale telemetry or failed solves (default {failsafe})",
    )
    group.add_argument(
        "--telemetry-timeout",
        type=float,
        default=_DEFAULTS["telemetry_timeout_s"],
        metavar="S",
        help="failsafe when telemetry is older than this "
        f"(default {_DEFAULTS['telemetry_timeout_s']} s)",
    )
    group.add_argument(
        "--max-failures",
        type=int,
        default=_DEFAULTS["max_failures"],
        metavar="K",
        help="failsafe after K failed or late solves in a row "
        f"(default {_DEFAULTS['max_failures']})",
    )
    group.add_argument(
        "--plan-max-age",
        type=float,
        default=_DEFAULTS["plan_max_age_s"],
        metavar="S",
        help="a late solve flies the previous plan's control for now while that plan is "
        "younger than S, then a level attitude at hover thrust "
        f"(default {_DEFAULTS['plan_max_age_s']} s)",
    )
    group.add_argument(
        "--divergence",
        type=float,
        default=_DEFAULTS["divergence_m"],
        metavar="M",
        help="failsafe when the measured position is more than M from the plan's prediction "
        f"for now (default {_DEFAULTS['divergence_m']} m)",
    )


def policy_arguments(args: argparse.Namespace) -> dict:
    """The flags above as `start_bridge`'s keyword arguments."""
    return {
        "failsafe": args.failsafe,
        "telemetry_timeout_s": args.telemetry_timeout,
        "max_failures": args.max_failures,
        "plan_max_age_s": args.plan_max_age,
        "divergence_m": args.divergence,
    }
