"""The `reference:` of a problem file: paths, a setpoint, attitude keyframes.

A path reference gives position (in the position's dimension: 2 or 3 numbers), velocity and
heading (the path tangent) to the reference factor.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, field_validator

from schemas.common import Quat, Strict, Vec2or3


class HoverReference(Strict):
    type: Literal["hover"]
    position: Vec2or3 = Field(description="m, the point to hold (2 or 3 numbers)")
    yaw: float = Field(0.0, description="rad, heading held")


class LineReference(Strict):
    """From start to end at constant speed, then hold at end."""

    type: Literal["line"]
    start: Vec2or3 = Field(description="m, where the line starts at t = 0")
    end: Vec2or3 = Field(description="m, where it ends (then held)")
    speed: float = Field(gt=0.0, description="m/s")
    yaw: float = Field(0.0, description="rad, heading of the multirotor presets")


class CircleReference(Strict):
    type: Literal["circle"]
    radius: float = Field(gt=0.0, description="m")
    speed: float = Field(gt=0.0, description="m/s along the circle")
    height: float = Field(1.0, description="m, z of the circle (ignored for a 2-D position)")
    center: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        [0.0, 0.0], description="m, x and y of the centre; the path starts at center + [radius, 0]"
    )
    clockwise: bool = Field(False, description="seen from above; default counter-clockwise")
    yaw: float = Field(0.0, description="rad, heading of the multirotor presets")


class FigureEightReference(Strict):
    """Lemniscate of Gerono: x = a sin(wt), y = (b/2) sin(2wt); period in seconds."""

    type: Literal["figure_eight"]
    size: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        [2.0, 2.0], description="m, [a, b]: half-width in x and full height in y"
    )
    period: float = Field(gt=0.0, description="s for one full figure eight")
    height: float = Field(1.0, description="m, z of the path (ignored for a 2-D position)")
    center: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        [0.0, 0.0], description="m, x and y of the crossing point"
    )
    yaw: float = Field(0.0, description="rad, heading of the multirotor presets")


class Waypoint(Strict):
    t: float = Field(ge=0.0, description="s, strictly increasing along the list")
    position: Vec2or3 = Field(description="m, in the position's dimension (2 or 3 numbers)")


class WaypointsReference(Strict):
    """Piecewise-linear in time through timed waypoints; holds the last one."""

    type: Literal["waypoints"]
    points: list[Waypoint] = Field(
        min_length=1, description="timed waypoints: [{t, position}, ...], t increasing"
    )
    yaw: float = Field(0.0, description="rad, heading of the multirotor presets")

    @field_validator("points")
    @classmethod
    def _increasing(cls, pts: list[Waypoint]) -> list[Waypoint]:
        return _strictly_increasing(pts, "waypoint")


class SetpointReference(Strict):
    """A constant target state, per component in wire form (only the components the reference
    and terminal factors weight are needed)."""

    type: Literal["setpoint"]
    state: dict[str, list[float]] = Field(
        description="component -> wire value (SO3 a quaternion w, x, y, z; R<n> n numbers)"
    )


class AttitudeKeyframe(Strict):
    t: float = Field(ge=0.0, description="s, strictly increasing along the list")
    q: Quat = Field(description="unit quaternion w, x, y, z (body to world)")

    @field_validator("q")
    @classmethod
    def _unit(cls, q: list[float]) -> list[float]:
        if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-3:
            raise ValueError("quaternion must have unit norm")
        return q


class AttitudeReference(Strict):
    """Slerp between timed orientations (constant body rate between keyframes)."""

    type: Literal["attitude"]
    keyframes: list[AttitudeKeyframe] = Field(
        min_length=1, description="timed orientations: [{t, q}, ...], t increasing"
    )

    @field_validator("keyframes")
    @classmethod
    def _increasing(cls, kf: list[AttitudeKeyframe]) -> list[AttitudeKeyframe]:
        return _strictly_increasing(kf, "keyframe")


Reference = Annotated[
    HoverReference
    | LineReference
    | CircleReference
    | FigureEightReference
    | WaypointsReference
    | SetpointReference
    | AttitudeReference,
    Field(discriminator="type"),
]
TRANSLATION_REFERENCES = ("hover", "line", "circle", "figure_eight", "waypoints")


def _strictly_increasing(items: list, what: str) -> list:
    if any(b.t <= a.t for a, b in zip(items, items[1:], strict=False)):
        raise ValueError(f"{what} times must increase strictly")
    return items
