"""Field types every part of the problem file shares."""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec2or3 = Annotated[
    list[float], Field(min_length=2, max_length=3, description="in the position's dimension")
]
Quat = Annotated[
    list[float], Field(min_length=4, max_length=4, description="unit quaternion w, x, y, z")
]
Sigma = Annotated[float, Field(gt=0.0, description="standard deviation")]
SigmaSpec = Sigma | list[Annotated[float, Field(gt=0.0)]]
# an expression of the safe language (schemas/expressions.py): text, a number or a list of them
Expr = str | float | list[str | float | list[str | float]]
Name = Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", max_length=64)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


def finite(values: list[float]) -> list[float]:
    if not all(math.isfinite(x) for x in values):
        raise ValueError("values must be finite numbers")
    return values
