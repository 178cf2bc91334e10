"""A problem's neighbours: other graphmpc instances whose published plans it avoids (docs/fleet.md).

Each neighbour's latest plan (`graphmpc/@v1/<instance>/plan`) becomes a moving obstacle in this
horizon: its planned position at each of this horizon's step times, kept out of a disc (2-D) or
ball (3-D) of radius `radius + own_radius + margin` by the distance CBF of the obstacles (eq.
19, or the vCBF with `gamma`). The number of neighbours is not known when the kernel is
compiled: `slots` barrier rows are compiled, every one switched on or off by a kernel parameter,
so neighbours come and go without a recompile.
"""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas import manifolds
from schemas.common import Sigma, Strict

# an instance name (schemas/keys.py INSTANCE_PATTERN) with the glob characters of fnmatch
INSTANCE_GLOB = re.compile(r"^[A-Za-z0-9_\-.*?\[\]!]+$")
MAX_SLOTS = 16

InstanceGlob = Annotated[
    str,
    Field(
        min_length=1,
        max_length=128,
        description="an instance name, or a shell-style pattern of them (`rover_*`, `uav_?`)",
    ),
]


class Neighbours(Strict):
    """`neighbours:` other vehicles to avoid through the plans they publish."""

    instances: list[InstanceGlob] = Field(
        min_length=1,
        max_length=64,
        description="instances whose plans to avoid: names or shell-style patterns (fnmatch: "
        "`*`, `?`, `[...]`); this problem's own instance never matches",
    )
    slots: int = Field(
        4,
        ge=1,
        le=MAX_SLOTS,
        description="barrier rows compiled per step: the most neighbours avoided at once (the "
        "nearest ones, when more are heard); an unused slot is switched off by a parameter",
    )
    radius: float = Field(gt=0.0, description="m, each neighbour's body radius")
    own_radius: float | None = Field(
        None, ge=0.0, description="m, this vehicle's body radius; default `radius`"
    )
    margin: float = Field(
        0.0,
        ge=0.0,
        description="m added to the safe distance radius + own_radius (as an obstacle's margin)",
    )
    alpha: float = Field(gt=0.0, description="1/s, the barrier's class-K gain (as cbf's)")
    gamma: float = Field(
        0.0,
        ge=0.0,
        description="s, 0: the distance CBF (eq. 19); > 0: the velocity-extended CBF (eqs. "
        "20-22, needs a position velocity that is a function of the state)",
    )
    sigma: Sigma = Field(
        description="of each neighbour's hinge row (if hard: only its entry in residuals)"
    )
    hard: bool = Field(
        False,
        description="enforce by augmented Lagrangian (docs/constraints.md) instead of penalising",
    )
    stale_after: float = Field(
        0.5,
        gt=0.0,
        le=60.0,
        description="s: a plan older than this (its t against this solve's t) is no longer "
        "believed as planned: its positions are kept, their radius grows at speed_bound",
    )
    speed_bound: float = Field(
        gt=0.0,
        description="m/s, the fastest any neighbour moves: a plan that implies more is refused "
        "as implausible; a stale plan's radius grows at it",
    )
    drop_after: float = Field(
        1.0,
        gt=0.0,
        le=600.0,
        description="s (wall clock): a neighbour whose liveliness token is gone this long is "
        "dropped",
    )

    @field_validator("instances")
    @classmethod
    def _globs(cls, values: list[str]) -> list[str]:
        for i, v in enumerate(values):
            if not INSTANCE_GLOB.match(v):
                raise ValueError(
                    f"instances[{i}]: {v!r} is not an instance name or pattern (letters, digits, "
                    "_ - . and the glob characters * ? [ ] !)"
                )
        return values

    @model_validator(mode="after")
    def _own(self) -> Neighbours:
        if self.own_radius is None:
            self.own_radius = self.radius
        return self

    @property
    def safe_distance(self) -> float:
        """m between the two centres that the barrier keeps (before any staleness growth)."""
        assert self.own_radius is not None
        return self.radius + self.own_radius + self.margin


def wire_translation(manifold: str, value: list[float]) -> list[float]:
    """The position part of a component's wire value, as a neighbour or the dashboard reads a
    plan: SE2 [x, y, theta] -> x, y; SE3 [qw, qx, qy, qz, x, y, z] -> x, y, z; R2/R3 itself.
    ValueError for a value of the wrong length or a manifold without a translation."""
    spec = manifolds.spec(manifold)
    if not spec.translation:
        raise ValueError(f"{manifold} has no translation")
    if len(value) != spec.wire:
        raise ValueError(f"{manifold} needs {spec.wire} numbers, got {len(value)}")
    if manifold == "SE2":
        return list(value[:2])
    if manifold == "SE3":
        return list(value[4:7])
    return list(value)


class PlanView(BaseModel):
    """What a neighbour reads of a Plan (schemas.messages.Plan): its time, status, states and
    problem. Everything else is skipped by the JSON parser without being built: a full plan's
    residuals, constraints and reference are most of its bytes (a rover's 15.7 kB plan: 99 us
    read so, 430 us through json.loads). Strict (no "1" for 1, no true for 1.0); NaN and
    Infinity parse, for the reader to count as non-finite."""

    model_config = ConfigDict(extra="ignore", strict=True)

    t: float
    status: str
    states: list[dict[str, list[float]]]
    catalogue_id: str = ""
