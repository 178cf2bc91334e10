"""The `px4:` block of a problem file: how the plan's first control becomes one MAVSDK offboard
setpoint, as expressions over the state, the controls and the model's parameters.

Each setpoint type is one of PX4's offboard inputs (world ENU / body FLU here; the bridge turns
them into NED/FRD at the edge):

  attitude_rate   body_rate (3, FLU rad/s) and thrust (0..1): multicopters
  velocity_body   velocity (3, body FLU m/s) and yaw_rate (rad/s): rovers, boats
  velocity_ned    velocity (ENU m/s, 2 or 3 numbers) and yaw (rad, from east): anything moving
  position_ned    position (ENU m) and yaw (rad): anything with a position

Expressions use the problem's expression language (schemas/expressions.py, parsed and shape
checked, never evaluated as Python). The quadrotor and universal presets map to attitude_rate
without a block, and so does an expression model written as one (`R: omega` body rates on SO3,
`p: v`, and a scalar `thrust` control in newtons with parameters m and g): `mapping_for`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field

from schemas.common import Expr, Strict

if TYPE_CHECKING:
    from schemas.problem import Problem

SETPOINT_TYPES = ("attitude_rate", "velocity_body", "velocity_ned", "position_ned")
DEFAULT_HOVER_THRUST = 0.5  # PX4's MPC_THR_HOVER default


class AttitudeRateMapping(Strict):
    setpoint: Literal["attitude_rate"]
    body_rate: Expr = Field(description="body rates, FLU rad/s (3,)")
    thrust: Expr = Field(description="collective thrust normalised 0..1 (PX4's), scalar")
    hover_thrust: float = Field(
        DEFAULT_HOVER_THRUST,
        gt=0.0,
        le=1.0,
        description="the normalised thrust that holds hover: the failsafe's level setpoint",
    )


class VelocityBodyMapping(Strict):
    setpoint: Literal["velocity_body"]
    velocity: Expr = Field(description="body velocity, FLU m/s (3,) (rovers, boats: [v, 0, 0])")
    yaw_rate: Expr = Field(description="yaw rate, rad/s (counter-clockwise from above)")


class VelocityNedMapping(Strict):
    setpoint: Literal["velocity_ned"]
    velocity: Expr = Field(description="world velocity, ENU m/s (2,) or (3,)")
    yaw: Expr | None = Field(None, description="heading, rad from east; none: keep heading")


class PositionNedMapping(Strict):
    setpoint: Literal["position_ned"]
    position: Expr = Field(description="world position, ENU m (2,) or (3,)")
    yaw: Expr | None = Field(None, description="heading, rad from east; none: keep heading")


Px4Mapping = Annotated[
    AttitudeRateMapping | VelocityBodyMapping | VelocityNedMapping | PositionNedMapping,
    Field(discriminator="setpoint"),
]

# Per setpoint type, per field: the shapes it may have (shape () is a scalar)
SHAPES: dict[str, dict[str, tuple[tuple[int, ...], ...]]] = {
    "attitude_rate": {"body_rate": ((3,),), "thrust": ((),)},
    "velocity_body": {"velocity": ((3,),), "yaw_rate": ((),)},
    "velocity_ned": {"velocity": ((2,), (3,)), "yaw": ((),)},
    "position_ned": {"position": ((2,), (3,)), "yaw": ((),)},
}

HOW_TO_ADD = (
    "add a `px4:` block mapping the plan onto one PX4 offboard setpoint (docs/px4.md), e.g. "
    "`px4: {setpoint: velocity_body, velocity: '[v, 0, 0]', yaw_rate: w}` for a rover, or "
    "`px4: {setpoint: attitude_rate, body_rate: omega, thrust: 'thrust / (m * g) * 0.5'}`"
)


AnyMapping = AttitudeRateMapping | VelocityBodyMapping | VelocityNedMapping | PositionNedMapping


def mapping_for(problem: Problem) -> AnyMapping | None:
    """The problem's px4 mapping: its `px4:` block, else the one a multicopter implies (the
    presets; an expression model with body rates on SO3, p: v and a thrust control in newtons
    with parameters m and g), else None."""
    if problem.px4 is not None:
        return problem.px4
    model = problem.model
    kind = getattr(model, "type", "")
    if kind == "quadrotor":
        hover = float(model.hover_thrust)  # type: ignore[union-attr]
        return AttitudeRateMapping(
            setpoint="attitude_rate",
            body_rate="omega",
            thrust=f"thrust / (m * g) * {hover!r}",
            hover_thrust=hover,
        )
    if kind == "universal":
        return AttitudeRateMapping(
            setpoint="attitude_rate",
            body_rate="omega",
            thrust=f"acc[2] / g * {DEFAULT_HOVER_THRUST!r}",
        )
    if kind != "expression":
        return None
    spec = problem.expression_model
    rates = [
        f.strip()
        for c, man in problem.state.items()
        if man == "SO3" and isinstance(f := spec.dynamics.get(c), str)
    ]
    rate = next((r for r in rates if r in problem.controls and problem.controls[r].dim == 3), None)
    thrust = problem.controls.get("thrust")
    params = spec.parameters
    scalar = all(isinstance(params.get(n), int | float) for n in ("m", "g"))
    pos = problem.position
    moves = pos is not None and problem.velocity_component(pos) is not None
    if rate is None or thrust is None or thrust.dim != 1 or not scalar or not moves:
        return None
    return AttitudeRateMapping(
        setpoint="attitude_rate",
        body_rate=rate,
        thrust=f"thrust / (m * g) * {DEFAULT_HOVER_THRUST!r}",
    )
