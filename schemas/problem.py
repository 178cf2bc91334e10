"""The YAML problem file: the single source of truth for what a graphmpc problem may say.

Units are SI (m, s, rad, N, kg). Weights are standard deviations (`sigma`), as gtsam noise models
take them. Unknown keys are errors everywhere.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Quat = Annotated[
    list[float], Field(min_length=4, max_length=4, description="unit quaternion w, x, y, z")
]
Sigma = Annotated[float, Field(gt=0.0, description="standard deviation")]
SigmaSpec = Sigma | list[Annotated[float, Field(gt=0.0)]]

MANIFOLD_PATTERN = re.compile(r"^(SO3|SE3|R[1-9][0-9]?)$")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


def _finite(values: list[float]) -> list[float]:
    if not all(math.isfinite(x) for x in values):
        raise ValueError("values must be finite numbers")
    return values


def manifold_dim(manifold: str) -> int:
    """Tangent dimension of a manifold name (SO3 → 3, SE3 → 6, Rn → n)."""
    if manifold == "SO3":
        return 3
    if manifold == "SE3":
        return 6
    return int(manifold[1:])


def manifold_ambient(manifold: str) -> int:
    """Numbers of a component on the wire: quaternion for SO3, [qw qx qy qz x y z] for SE3."""
    if manifold == "SO3":
        return 4
    if manifold == "SE3":
        return 7
    return int(manifold[1:])


# ---------------------------------------------------------------------------------------- models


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

    @field_validator("drag")
    @classmethod
    def _drag_nonnegative(cls, v: list[float]) -> list[float]:
        if any(d < 0 for d in _finite(v)):
            raise ValueError("drag coefficients must be >= 0")
        return v


class UniversalModel(Strict):
    """Eq. (9): u = [omega, a] with a the specific force in the body frame."""

    type: Literal["universal"]
    gravity: float = Field(9.81, gt=0.0, description="m/s^2")
    mass: float = Field(1.0, gt=0.0, description="kg (used only to report thrust)")


class RigidBodyAttitudeModel(Strict):
    """A spacecraft's attitude: R in SO(3), body rate omega, torque input, Euler's equations."""

    type: Literal["rigid_body_attitude"]
    inertia: Vec3 = Field(description="principal moments of inertia, kg m^2")

    @field_validator("inertia")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(i <= 0 for i in _finite(v)):
            raise ValueError("moments of inertia must be > 0")
        return v


Model = Annotated[
    QuadrotorModel | UniversalModel | RigidBodyAttitudeModel, Field(discriminator="type")
]

# What each model needs of the file: state component names with their manifold, control names
# with their dimension, in the order the model stacks them into its vectors.
MODEL_STATE: dict[str, dict[str, str]] = {
    "quadrotor": {"R": "SO3", "p": "R3", "v": "R3"},
    "universal": {"R": "SO3", "p": "R3", "v": "R3"},
    "rigid_body_attitude": {"R": "SO3", "omega": "R3"},
}
MODEL_CONTROLS: dict[str, dict[str, int]] = {
    "quadrotor": {"omega": 3, "thrust": 1},
    "universal": {"omega": 3, "acc": 3},
    "rigid_body_attitude": {"torque": 3},
}


class ControlSpec(Strict):
    dim: int = Field(ge=1, le=12)
    min: list[float] | None = Field(None, description="lower bound per element")
    max: list[float] | None = Field(None, description="upper bound per element")

    @model_validator(mode="after")
    def _bounds(self) -> ControlSpec:
        for name in ("min", "max"):
            b = getattr(self, name)
            if b is not None:
                if len(b) != self.dim:
                    raise ValueError(f"{name} must have {self.dim} elements (dim), got {len(b)}")
                _finite(b)
        if self.min is not None and self.max is not None:
            if any(lo > hi for lo, hi in zip(self.min, self.max, strict=True)):
                raise ValueError("min must be <= max element-wise")
        return self


class Horizon(Strict):
    steps: int = Field(ge=1, le=400, description="N: controls u_0..u_{N-1}, states x_0..x_N")
    dt: float = Field(gt=0.0, le=1.0, description="s between states")


# ------------------------------------------------------------------------------------- reference


class HoverReference(Strict):
    type: Literal["hover"]
    position: Vec3
    yaw: float = 0.0


class LineReference(Strict):
    """From start to end at constant speed, then hold at end."""

    type: Literal["line"]
    start: Vec3
    end: Vec3
    speed: float = Field(gt=0.0, description="m/s")
    yaw: float = 0.0


class CircleReference(Strict):
    type: Literal["circle"]
    radius: float = Field(gt=0.0, description="m")
    speed: float = Field(gt=0.0, description="m/s along the circle")
    height: float = Field(1.0, description="m")
    center: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.0]
    clockwise: bool = False
    yaw: float = 0.0


class FigureEightReference(Strict):
    """Lemniscate of Gerono: x = a sin(wt), y = (b/2) sin(2wt); period in seconds."""

    type: Literal["figure_eight"]
    size: Annotated[list[float], Field(min_length=2, max_length=2)] = [2.0, 2.0]
    period: float = Field(gt=0.0, description="s for one full figure eight")
    height: float = 1.0
    center: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.0]
    yaw: float = 0.0


class Waypoint(Strict):
    t: float = Field(ge=0.0, description="s")
    position: Vec3


class WaypointsReference(Strict):
    """Piecewise-linear in time through timed waypoints; holds the last one."""

    type: Literal["waypoints"]
    points: list[Waypoint] = Field(min_length=1)
    yaw: float = 0.0

    @field_validator("points")
    @classmethod
    def _increasing(cls, pts: list[Waypoint]) -> list[Waypoint]:
        if any(b.t <= a.t for a, b in zip(pts, pts[1:], strict=False)):
            raise ValueError("waypoint times must increase strictly")
        return pts


class AttitudeKeyframe(Strict):
    t: float = Field(ge=0.0)
    q: Quat

    @field_validator("q")
    @classmethod
    def _unit(cls, q: list[float]) -> list[float]:
        _finite(q)
        if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-3:
            raise ValueError("quaternion must have unit norm")
        return q


class AttitudeReference(Strict):
    """Slerp between timed orientations (constant body rate between keyframes)."""

    type: Literal["attitude"]
    keyframes: list[AttitudeKeyframe] = Field(min_length=1)

    @field_validator("keyframes")
    @classmethod
    def _increasing(cls, kf: list[AttitudeKeyframe]) -> list[AttitudeKeyframe]:
        if any(b.t <= a.t for a, b in zip(kf, kf[1:], strict=False)):
            raise ValueError("keyframe times must increase strictly")
        return kf


Reference = Annotated[
    HoverReference
    | LineReference
    | CircleReference
    | FigureEightReference
    | WaypointsReference
    | AttitudeReference,
    Field(discriminator="type"),
]
TRANSLATION_REFERENCES = ("hover", "line", "circle", "figure_eight", "waypoints")

# --------------------------------------------------------------------------------------- factors


class DynamicsFactor(Strict):
    """Eq. (10). Noise from eq. (11) through sigma_acc/sigma_omega, or explicit per-row sigmas."""

    type: Literal["dynamics"]
    sigma_acc: Sigma | None = Field(None, description="sigma_a of eq. (11), m/s^2")
    sigma_omega: Sigma | None = Field(None, description="sigma_omega of eq. (11), rad/s")
    sigma: dict[str, SigmaSpec] | None = Field(
        None, description="explicit sigma per state component of the residual"
    )
    regularization: float = Field(
        0.05,
        gt=0.0,
        le=1.0,
        description="eq. (11) is singular (its p/v block has rank 3); this fraction of each "
        "diagonal is added so the noise model is positive definite",
    )

    @model_validator(mode="after")
    def _one_noise(self) -> DynamicsFactor:
        paper = self.sigma_acc is not None or self.sigma_omega is not None
        if paper and self.sigma is not None:
            raise ValueError("give either sigma_acc/sigma_omega (eq. 11) or sigma, not both")
        if not paper and self.sigma is None:
            raise ValueError("give sigma_acc and sigma_omega (eq. 11) or sigma")
        if paper and (self.sigma_acc is None or self.sigma_omega is None):
            raise ValueError("eq. (11) needs both sigma_acc and sigma_omega")
        return self


class ReferenceFactor(Strict):
    """Eq. (14): x_k ⊟ x_k^ref per component, k = 1..N (k = N too unless a terminal factor)."""

    type: Literal["reference"]
    sigma: dict[str, SigmaSpec]


class TerminalFactor(Strict):
    """x_N ⊟ x_N^ref with its own sigmas (the P of eq. 4)."""

    type: Literal["terminal"]
    sigma: dict[str, SigmaSpec]


class ControlReferenceFactor(Strict):
    """u_k - u_k^ref (hover thrust, zero rates / the reference's feed-forward)."""

    type: Literal["control_reference"]
    sigma: SigmaSpec


class ControlRateFactor(Strict):
    """Eq. (13): u_k - u_{k-1}."""

    type: Literal["control_rate"]
    sigma: SigmaSpec


class ControlBoundsFactor(Strict):
    """Eq. (12): hinge on the controls' min/max."""

    type: Literal["control_bounds"]
    sigma: Sigma


class CbfFactor(Strict):
    """Eq. (19): distance CBF, max(-(dh + alpha h), 0) with h = 1/d_safe - 1/d."""

    type: Literal["cbf"]
    alpha: float = Field(gt=0.0)
    margin: float = Field(0.0, ge=0.0, description="m added to each obstacle radius (d_safe)")
    sigma: Sigma
    obstacles: list[str] | None = Field(None, description="names; default all obstacles")


class VcbfFactor(Strict):
    """Eqs. (20)-(22): velocity-extended CBF with the obstacle's velocity."""

    type: Literal["vcbf"]
    alpha: float = Field(gt=0.0)
    gamma: float = Field(ge=0.0)
    margin: float = Field(0.0, ge=0.0)
    sigma: Sigma
    obstacles: list[str] | None = None


class GeofenceFactor(Strict):
    """Fig. 3b: a CBF per half-space of the problem's geofence."""

    type: Literal["geofence"]
    alpha: float = Field(gt=0.0)
    margin: float = Field(0.0, ge=0.0)
    sigma: Sigma


Factor = Annotated[
    DynamicsFactor
    | ReferenceFactor
    | TerminalFactor
    | ControlReferenceFactor
    | ControlRateFactor
    | ControlBoundsFactor
    | CbfFactor
    | VcbfFactor
    | GeofenceFactor,
    Field(discriminator="type"),
]

# ------------------------------------------------------------------------------------- obstacles


class StaticMotion(Strict):
    type: Literal["static"]


class ConstantVelocityMotion(Strict):
    type: Literal["constant_velocity"]
    velocity: Vec3


class EllipticalMotion(Strict):
    """Uniform-speed motion on an ellipse in the horizontal plane around the obstacle's center."""

    type: Literal["elliptical"]
    semi_axes: Annotated[list[float], Field(min_length=2, max_length=2)]
    speed: float = Field(gt=0.0, description="m/s along the ellipse")
    phase: float = Field(0.0, description="rad at t = 0")

    @field_validator("semi_axes")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(a <= 0 for a in _finite(v)):
            raise ValueError("semi-axes must be > 0")
        return v


Motion = Annotated[
    StaticMotion | ConstantVelocityMotion | EllipticalMotion, Field(discriminator="type")
]


class Obstacle(Strict):
    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_\-]*$")
    shape: Literal["sphere", "cylinder"] = Field(
        description="cylinder: vertical and unbounded in z, distance measured in the xy-plane"
    )
    center: Vec3
    radius: float = Field(gt=0.0)
    motion: Motion = Field(default_factory=lambda: StaticMotion(type="static"))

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

    @field_validator("center")
    @classmethod
    def _finite_center(cls, v: list[float]) -> list[float]:
        return _finite(v)


class HalfSpace(Strict):
    """The safe side is normal . p <= offset."""

    normal: Vec3
    offset: float

    @field_validator("normal")
    @classmethod
    def _nonzero(cls, n: list[float]) -> list[float]:
        if math.sqrt(sum(x * x for x in _finite(n))) < 1e-9:
            raise ValueError("normal must be non-zero")
        return n


class BoxGeofence(Strict):
    type: Literal["box"]
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> BoxGeofence:
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError("min must be < max element-wise")
        return self

    def halfspaces(self) -> list[HalfSpace]:
        out = []
        for axis in range(3):
            e = [0.0, 0.0, 0.0]
            e[axis] = 1.0
            out.append(HalfSpace(normal=list(e), offset=self.max[axis]))
            e[axis] = -1.0
            out.append(HalfSpace(normal=list(e), offset=-self.min[axis]))
        return out


class HalfSpaceGeofence(Strict):
    type: Literal["halfspaces"]
    planes: list[HalfSpace] = Field(min_length=1)

    def halfspaces(self) -> list[HalfSpace]:
        return list(self.planes)


Geofence = Annotated[BoxGeofence | HalfSpaceGeofence, Field(discriminator="type")]

# ---------------------------------------------------------------------------------------- solver


class Solver(Strict):
    type: Literal["gauss_newton", "levenberg_marquardt"] = "gauss_newton"
    mode: Literal["converge", "realtime"] = Field(
        "realtime",
        description="realtime: exactly `iterations` per tick (as acados' RTI); converge: iterate "
        "until the tolerances or max_iterations",
    )
    iterations: int = Field(2, ge=1, le=100, description="per tick in realtime mode")
    max_iterations: int = Field(20, ge=1, le=1000, description="cap in converge mode")
    relative_tolerance: float = Field(1e-4, ge=0.0)
    absolute_tolerance: float = Field(1e-6, ge=0.0)
    deadline_ms: float | None = Field(
        None, gt=0.0, description="return the best iterate so far with status deadline"
    )
    warm_start: Literal["shift", "none"] = "shift"
    initial_sigma: float = Field(1e-4, gt=0.0, description="prior on x_0 (P_0 of eq. 8)")
    rate_hz: float | None = Field(
        None, gt=0.0, le=1000.0, description="receding-horizon tick rate; default 1/horizon.dt"
    )


# --------------------------------------------------------------------------------------- problem


class Problem(Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", description="also the default instance name")
    description: str = ""
    model: Model
    state: dict[str, str] = Field(description="component name -> manifold (SO3, SE3, R<n>)")
    controls: dict[str, ControlSpec]
    horizon: Horizon
    reference: Reference
    factors: list[Factor] = Field(min_length=1)
    obstacles: list[Obstacle] = Field(default_factory=list)
    geofence: Geofence | None = None
    initial_state: dict[str, list[float]]
    solver: Solver = Field(default_factory=Solver)

    @field_validator("state")
    @classmethod
    def _manifolds(cls, state: dict[str, str]) -> dict[str, str]:
        for name, m in state.items():
            if not MANIFOLD_PATTERN.match(m):
                raise ValueError(f"component {name}: manifold must be SO3, SE3 or R<n>, got {m!r}")
        return state

    @model_validator(mode="after")
    def _consistent(self) -> Problem:
        kind = self.model.type
        need_state = MODEL_STATE[kind]
        if self.state != need_state:
            want = ", ".join(f"{k}: {v}" for k, v in need_state.items())
            raise ValueError(f"state: model {kind} needs exactly the components {{{want}}}")
        need_ctrl = MODEL_CONTROLS[kind]
        got_ctrl = {k: c.dim for k, c in self.controls.items()}
        if got_ctrl != need_ctrl:
            want = ", ".join(f"{k} (dim {v})" for k, v in need_ctrl.items())
            raise ValueError(f"controls: model {kind} needs exactly the controls {want}")
        self._check_initial_state()
        self._check_factors()
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise ValueError("obstacles: names must be unique")
        is_attitude = self.reference.type == "attitude"
        if is_attitude != (kind == "rigid_body_attitude"):
            raise ValueError(f"reference: type {self.reference.type} does not fit model {kind}")
        return self

    def _check_initial_state(self) -> None:
        if set(self.initial_state) != set(self.state):
            raise ValueError(f"initial_state: needs exactly the components {sorted(self.state)}")
        for name, value in self.initial_state.items():
            n = manifold_ambient(self.state[name])
            if len(value) != n:
                raise ValueError(f"initial_state.{name}: needs {n} numbers, got {len(value)}")
            _finite(value)
            if self.state[name] in ("SO3", "SE3"):
                norm = math.sqrt(sum(x * x for x in value[:4]))
                if abs(norm - 1.0) > 1e-3:
                    raise ValueError(f"initial_state.{name}: quaternion must have unit norm")

    def _check_factors(self) -> None:
        kinds = [f.type for f in self.factors]
        if kinds.count("dynamics") != 1:
            raise ValueError("factors: exactly one dynamics factor is needed")
        for single in ("reference", "terminal", "control_rate", "control_bounds", "geofence"):
            if kinds.count(single) > 1:
                raise ValueError(f"factors: at most one {single} factor")
        m = sum(c.dim for c in self.controls.values())
        names = {o.name for o in self.obstacles}
        for i, f in enumerate(self.factors):
            where = f"factors[{i}]"
            if isinstance(f, ReferenceFactor | TerminalFactor) or (
                isinstance(f, DynamicsFactor) and f.sigma is not None
            ):
                for comp, s in (f.sigma or {}).items():
                    if comp not in self.state:
                        raise ValueError(f"{where}.sigma: unknown state component {comp!r}")
                    d = manifold_dim(self.state[comp])
                    if isinstance(s, list) and len(s) != d:
                        raise ValueError(f"{where}.sigma.{comp}: needs {d} sigmas, got {len(s)}")
                if isinstance(f, DynamicsFactor) and set(f.sigma or {}) != set(self.state):
                    raise ValueError(f"{where}.sigma: needs every state component")
            if isinstance(f, ControlRateFactor | ControlReferenceFactor):
                if isinstance(f.sigma, list) and len(f.sigma) != m:
                    raise ValueError(f"{where}.sigma: needs {m} sigmas (one per control element)")
            if isinstance(f, CbfFactor | VcbfFactor | GeofenceFactor):
                if "p" not in self.state:
                    raise ValueError(f"{where}: {f.type} needs a model with a position p")
            if isinstance(f, CbfFactor | VcbfFactor):
                for name in f.obstacles or []:
                    if name not in names:
                        raise ValueError(f"{where}.obstacles: unknown obstacle {name!r}")
            if isinstance(f, DynamicsFactor) and f.sigma is None and "v" not in self.state:
                raise ValueError(f"{where}: eq. (11) noise is for models with p, v; give sigma")
            if isinstance(f, ControlBoundsFactor):
                if all(c.min is None and c.max is None for c in self.controls.values()):
                    raise ValueError(f"{where}: control_bounds needs controls with min or max")
            if isinstance(f, GeofenceFactor) and self.geofence is None:
                raise ValueError(f"{where}: geofence factor needs a geofence")

    # Convenience views used by the compiler and clients.
    @property
    def control_dim(self) -> int:
        return sum(c.dim for c in self.controls.values())

    def factor(self, kind: str) -> Any:
        return next((f for f in self.factors if f.type == kind), None)

    def rate_hz(self) -> float:
        return self.solver.rate_hz or 1.0 / self.horizon.dt
