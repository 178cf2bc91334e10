"""The bridge's knobs (`Policy`) and its failsafes: imported by the command-line flags
(service/commands/bridge_flags.py) without the bridge itself, which pulls in MAVSDK and the
model compiler."""

from __future__ import annotations

import math
from dataclasses import dataclass

FAILSAFES = ("hover", "hold", "land")


@dataclass(frozen=True)
class Policy:
    """The knobs of the machine (docs/px4.md, "Late solves and failsafes")."""

    period_s: float  # control period: a solve's deadline
    dt: float  # the plan's step (the problem's horizon.dt)
    max_failures: int = 3  # K failed or late solves in a row -> failsafe
    telemetry_timeout_s: float = 0.3
    plan_max_age_s: float = 0.25  # playback of the previous plan up to this age, then level
    divergence_m: float = 1.0  # |measured p - plan's predicted p| beyond this -> failsafe
    failsafe: str = "hold"

    def __post_init__(self) -> None:
        def bad(name: str, want: str, got: object) -> ValueError:
            return ValueError(f"{name} must be {want}, got {got!r}")

        if not (self.period_s > 0 and math.isfinite(self.period_s)):
            raise bad("period_s", "> 0", self.period_s)
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise bad("dt", "> 0", self.dt)
        if self.max_failures < 1:
            raise bad("max_failures", ">= 1", self.max_failures)
        if not self.telemetry_timeout_s > 0:
            raise bad("telemetry_timeout_s", "> 0", self.telemetry_timeout_s)
        if not self.plan_max_age_s >= 0:
            raise bad("plan_max_age_s", ">= 0", self.plan_max_age_s)
        if not self.divergence_m > 0:
            raise bad("divergence_m", "> 0", self.divergence_m)
        if self.failsafe not in FAILSAFES:
            raise bad("failsafe", f"one of {FAILSAFES}", self.failsafe)
