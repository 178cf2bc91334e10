"""Obstacles and the geofence: in the position's dimension (2-D: discs and half-planes)."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from schemas.common import Strict, Vec2or3


class StaticMotion(Strict):
    type: Literal["static"]


class ConstantVelocityMotion(Strict):
    type: Literal["constant_velocity"]
    velocity: Vec2or3 = Field(description="m/s, in the position's dimension")


class EllipticalMotion(Strict):
    """Uniform-speed motion on an ellipse in the horizontal plane around the obstacle's center."""

    type: Literal["elliptical"]
    semi_axes: Annotated[list[float], Field(min_length=2, max_length=2)]
    speed: float = Field(gt=0.0, description="m/s along the ellipse")
    phase: float = Field(0.0, description="rad at t = 0")

    @field_validator("semi_axes")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(a <= 0 for a in v):
            raise ValueError("semi-axes must be > 0")
        return v


Motion = Annotated[
    StaticMotion | ConstantVelocityMotion | EllipticalMotion, Field(discriminator="type")
]


class Obstacle(Strict):
    name: str = Field(
        pattern=r"^[A-Za-z_][A-Za-z0-9_\-]*$",
        description="unique; cbf/vcbf `obstacles:` and ObstacleUpdate messages name it",
    )
    shape: Literal["sphere", "cylinder"] = Field(
        description="cylinder: vertical and unbounded in z, distance measured in the xy-plane"
    )
    center: Vec2or3 = Field(
        description="m, at t = 0 (a cylinder's z is ignored); the centre of an elliptical motion"
    )
    radius: float = Field(gt=0.0, description="m; the CBF's safe distance adds its margin")
    motion: Motion = Field(
        default_factory=lambda: StaticMotion(type="static"),
        description="static (default), constant_velocity or elliptical",
    )

    @model_validator(mode="before")
    @classmethod
    def _velocity_shorthand(cls, data: Any) -> Any:
        # `velocity: [vx, vy, vz]` is shorthand for constant-velocity motion (zero = static).
        if isinstance(data, dict) and "velocity" in data:
            data = dict(data)
            vel = data.pop("velocity")
            if "motion" in data:
                raise ValueError("give either velocity or motion, not both")
            data["motion"] = {"type": "constant_velocity", "velocity": vel}
        return data


class HalfSpace(Strict):
    """The safe side is normal . p <= offset."""

    normal: Vec2or3 = Field(description="points out of the allowed region (any length)")
    offset: float = Field(description="safe where normal . p <= offset (m times |normal|)")

    @field_validator("normal")
    @classmethod
    def _nonzero(cls, n: list[float]) -> list[float]:
        if math.sqrt(sum(x * x for x in n)) < 1e-9:
            raise ValueError("normal must be non-zero")
        return n


class BoxGeofence(Strict):
    type: Literal["box"]
    min: Vec2or3 = Field(description="m, lower corner")
    max: Vec2or3 = Field(description="m, upper corner")

    @model_validator(mode="after")
    def _ordered(self) -> BoxGeofence:
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError("min must be < max element-wise")
        return self

    def halfspaces(self) -> list[HalfSpace]:
        out = []
        n = len(self.min)
        for axis in range(n):
            e = [0.0] * n
            e[axis] = 1.0
            out.append(HalfSpace(normal=list(e), offset=self.max[axis]))
            e[axis] = -1.0
            out.append(HalfSpace(normal=list(e), offset=-self.min[axis]))
        return out


class HalfSpaceGeofence(Strict):
    type: Literal["halfspaces"]
    planes: list[HalfSpace] = Field(min_length=1, description="[{normal, offset}, ...]")

    def halfspaces(self) -> list[HalfSpace]:
        return list(self.planes)


Geofence = Annotated[BoxGeofence | HalfSpaceGeofence, Field(discriminator="type")]
