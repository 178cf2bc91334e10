"""The `model:` of a problem file: an expression model, or a preset that expands to one.

An expression model gives, per state component, its tangent velocity in continuous time:
R<n> its time derivative, SO2/SO3 the body angular rate, SE2 the body twist [vx, vy, w], SE3 the
body twist [w, v] (gtsam's order). The compiler differentiates it; nothing is hand-derived.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator

from schemas.common import Expr, Name, Strict, Vec3

Integrator = Literal["euler", "rk4", "eq10"]
INTEGRATOR_HELP = (
    "euler: x1 = x0 ⊞ dt f; rk4: four stages on the manifold; eq10: the paper's eq. (10), "
    "Log(R0^T R1) = dt w and p1 = p0 + dt v0 + dt²/2 v' for a position whose derivative is a "
    "state component"
)
Parameter = float | list[float] | list[list[float]]


class ExpressionModel(Strict):
    type: Literal["expression"]
    parameters: dict[Name, Parameter] = Field(
        default_factory=dict, description="constants the expressions may name: numbers or lists"
    )
    position: Name | None = Field(
        None,
        description="the component obstacle, geofence and path-reference factors use (R2/R3, "
        "or SE2/SE3 meaning its translation); default p when the state has one",
    )
    dynamics: dict[Name, Expr] = Field(
        description="per state component, its tangent velocity in continuous time"
    )
    integrator: Integrator = Field("rk4", description=INTEGRATOR_HELP)

    @field_validator("parameters")
    @classmethod
    def _rectangular(cls, params: dict[str, Parameter]) -> dict[str, Parameter]:
        for name, v in params.items():
            if isinstance(v, list) and v and isinstance(v[0], list):
                if len({len(r) for r in v}) != 1:  # type: ignore[arg-type]
                    raise ValueError(f"{name}: a matrix needs rows of equal length")
        return params


class QuadrotorModel(Strict):
    """Eq. (24): thrust along body z, body-rate input, linear drag in the body frame."""

    type: Literal["quadrotor"]
    mass: float = Field(1.0, gt=0.0, description="kg")
    drag: Vec3 = Field(
        default_factory=lambda: [0.0, 0.0, 0.0],
        description="diagonal of D, N/(m/s); drag force = -R D R^T v",
    )
    gravity: float = Field(9.81, gt=0.0, description="m/s^2")
    hover_thrust: float = Field(
        0.5,
        gt=0.0,
        le=1.0,
        description="normalised PX4 thrust (0..1) that holds hover; the MAVSDK bridge maps "
        "thrust_N / (mass * gravity) * hover_thrust to the setpoint",
    )
    integrator: Integrator = Field("eq10", description=INTEGRATOR_HELP)

    @field_validator("drag")
    @classmethod
    def _drag_nonnegative(cls, v: list[float]) -> list[float]:
        if any(d < 0 for d in v):
            raise ValueError("drag coefficients must be >= 0")
        return v

    def expression(self) -> ExpressionModel:
        return ExpressionModel(
            type="expression",
            parameters={"m": self.mass, "g": self.gravity, "D": list(self.drag)},
            position="p",
            dynamics={
                "R": "omega",
                "p": "v",
                "v": "R @ (thrust / m * e3 - diag(D) @ R.T @ v / m) - g * e3",
            },
            integrator=self.integrator,
        )


class UniversalModel(Strict):
    """Eq. (9): u = [omega, a] with a the specific force in the body frame."""

    type: Literal["universal"]
    gravity: float = Field(9.81, gt=0.0, description="m/s^2")
    mass: float = Field(1.0, gt=0.0, description="kg (used only to report thrust)")
    integrator: Integrator = Field("eq10", description=INTEGRATOR_HELP)

    def expression(self) -> ExpressionModel:
        return ExpressionModel(
            type="expression",
            parameters={"g": self.gravity},
            position="p",
            dynamics={"R": "omega", "p": "v", "v": "R @ acc - g * e3"},
            integrator=self.integrator,
        )


class RigidBodyAttitudeModel(Strict):
    """A spacecraft's attitude: R in SO(3), body rate omega, torque input, Euler's equations."""

    type: Literal["rigid_body_attitude"]
    inertia: Vec3 = Field(description="principal moments of inertia, kg m^2")
    integrator: Integrator = Field("eq10", description=INTEGRATOR_HELP)

    @field_validator("inertia")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(i <= 0 for i in v):
            raise ValueError("moments of inertia must be > 0")
        return v

    def expression(self) -> ExpressionModel:
        return ExpressionModel(
            type="expression",
            parameters={"J": list(self.inertia)},
            dynamics={"R": "omega", "omega": "(torque - cross(omega, J * omega)) / J"},
            integrator=self.integrator,
        )


Model = Annotated[
    ExpressionModel | QuadrotorModel | UniversalModel | RigidBodyAttitudeModel,
    Field(discriminator="type"),
]
Preset = QuadrotorModel | UniversalModel | RigidBodyAttitudeModel

# What each preset needs of the file: state component names with their manifold, control names
# with their dimension, in the order the model stacks them into its vectors.
PRESET_STATE: dict[str, dict[str, str]] = {
    "quadrotor": {"R": "SO3", "p": "R3", "v": "R3"},
    "universal": {"R": "SO3", "p": "R3", "v": "R3"},
    "rigid_body_attitude": {"R": "SO3", "omega": "R3"},
}
PRESET_CONTROLS: dict[str, dict[str, int]] = {
    "quadrotor": {"omega": 3, "thrust": 1},
    "universal": {"omega": 3, "acc": 3},
    "rigid_body_attitude": {"torque": 3},
}
