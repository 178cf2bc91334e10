"""Field types every part of the problem file shares, and the rules every number obeys.

Every number in a problem file is finite and within ±MAX_MAGNITUDE (`Strict` enforces both for
every model built on it, so a new field needs no validator of its own). No field takes `.inf` to
mean "unbounded": a bound that may be absent is optional (`deadline_ms`, a control's `min`/`max`,
`rate_hz`), and leaving it out is how a file says "none". The magnitude limit keeps squares and
products of the inputs far from float overflow (1e9**2 = 1e18) while allowing any physical
quantity in SI units a vehicle problem needs (a million km, 30 years in seconds).
"""

from __future__ import annotations

import keyword
import math
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

MAX_MAGNITUDE = 1e9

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
RESERVED_NAMES = frozenset(keyword.kwlist)  # None, True, False and the keywords: never a name


def _not_reserved(name: str) -> str:
    if name in RESERVED_NAMES:
        # an expression would read `None` as the constant, `lambda` as syntax, not the name
        raise ValueError(
            f"{name!r} is reserved (a Python keyword or constant): choose another name"
        )
    return name


Name = Annotated[
    str,
    Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", max_length=64),
    AfterValidator(_not_reserved),
]

# the pydantic error type of a number out of range; its ctx names the field below the model
OUT_OF_RANGE = "out_of_range"


def first_bad_number(data: Any, limit: float = MAX_MAGNITUDE) -> tuple[str, float] | None:
    """(path, value) of the first number that is not finite or beyond ±limit, else None.

    Iterative (a stack, not recursion), so deeply nested input cannot overflow the interpreter.
    Booleans are not numbers here (pydantic's strict types refuse them where a number belongs).
    """
    stack: list[tuple[Any, str]] = [(data, "")]
    while stack:
        value, where = stack.pop()
        if isinstance(value, float | int) and not isinstance(value, bool):
            if isinstance(value, int):
                # a huge int converts to inf (float() of a 4,400-digit int raises instead)
                if abs(value) > limit:
                    return where, math.inf if value > 0 else -math.inf
            elif not math.isfinite(value) or abs(value) > limit:
                return where, value
        elif isinstance(value, dict):
            items = list(value.items())
            stack.extend((v, f"{where}.{k}" if where else str(k)) for k, v in reversed(items))
        elif isinstance(value, list | tuple):
            stack.extend((v, f"{where}[{i}]") for i, v in reversed(list(enumerate(value))))
    return None


def range_error(path: str, value: float, limit: float = MAX_MAGNITUDE) -> PydanticCustomError:
    what = (
        "is not finite (every number must be)"
        if not math.isfinite(value)
        else f"is beyond ±{limit:g} (the limit on every number)"
    )
    return PydanticCustomError(
        OUT_OF_RANGE,
        "{field}: {value} " + what,
        {"field": path, "value": repr(value) if math.isfinite(value) else str(value)},
    )


class Strict(BaseModel):
    """Base of every problem-file model: unknown keys are errors, every number is finite and
    within ±MAX_MAGNITUDE (NaN/inf also refused by pydantic itself: allow_inf_nan=False)."""

    model_config = ConfigDict(extra="forbid", validate_default=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _numbers_in_range(cls, data: Any) -> Any:
        # on the raw input, so the path is the one the user wrote (e.g. an obstacle's
        # `velocity:` shorthand); the outermost model reports first, with the full path
        if isinstance(data, dict):
            bad = first_bad_number(data)
            if bad is not None:
                raise range_error(*bad)
        return data
