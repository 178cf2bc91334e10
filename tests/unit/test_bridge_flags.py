"""service/commands/bridge_flags.py: the bridge's flags, their defaults from its Policy, and the
command line a fleet hands each vehicle's run (policy_argv) carrying the same policy."""

from __future__ import annotations

import argparse

from service.bridge.policy import Policy
from service.commands.bridge_flags import add_policy_arguments, policy_arguments, policy_argv


def _parser(failsafe: str = "hold") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_policy_arguments(p, failsafe)
    return p


def test_defaults_are_the_policys_and_the_failsafe_the_commands() -> None:
    got = policy_arguments(_parser("hover").parse_args([]))
    default = Policy(period_s=0.05, dt=0.05)
    assert got["failsafe"] == "hover"
    for name in ("telemetry_timeout_s", "max_failures", "plan_max_age_s", "divergence_m"):
        assert got[name] == getattr(default, name), name


def test_a_vehicles_command_line_carries_the_fleets_policy() -> None:
    given = ["--failsafe", "land", "--telemetry-timeout", "1.0", "--max-failures", "5"]
    given += ["--plan-max-age", "0.75", "--divergence", "2.5"]
    fleet = _parser().parse_args(given)
    vehicle = _parser().parse_args(policy_argv(fleet))
    assert policy_arguments(vehicle) == policy_arguments(fleet)
    assert policy_arguments(vehicle)["telemetry_timeout_s"] == 1.0
