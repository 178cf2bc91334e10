"""Wire messages (JSON on Zenoh, encoding application/json) and the solver's Solution.

State values are keyed by the problem's component names: SO3 as a unit quaternion [w, x, y, z],
SE3 as [qw, qx, qy, qz, x, y, z], R<n> as n numbers. Controls are keyed by control names.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Position = Annotated[list[float], Field(min_length=2, max_length=3)]
Components = dict[str, list[float]]

SolveStatus = Literal[
    "converged",  # tolerances met (converge mode)
    "ok",  # realtime mode: the fixed iteration count ran
    "max_iterations",  # converge mode hit its cap
    "deadline",  # deadline_ms passed: the best iterate so far
    "diverged",  # cost became non-finite or the linear solve failed
    "invalid_state",  # x0 had NaN/inf
    # a hinge row (control_bounds, cbf, vcbf, geofence, inequality, barrier) is violated beyond
    # solver.violation_tolerance; `message` names the worst rows. The controls are still the
    # best iterate (soft constraints): the MAVSDK bridge flies them and counts the solve.
    "constraint_violation",
]
OK_STATUSES = ("converged", "ok", "max_iterations", "deadline")
# statuses whose controls may be flown: the OK ones and a plan that bends a soft constraint
USABLE_STATUSES = (*OK_STATUSES, "constraint_violation")


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _finite_components(value: Components) -> Components:
    for name, xs in value.items():
        if not all(isinstance(x, int | float) and math.isfinite(x) for x in xs):
            raise ValueError(f"{name}: values must be finite numbers")
    return value


class ObstacleUpdate(Message):
    """The obstacle's measured position and velocity at time t (constant-velocity prediction)."""

    name: str
    position: Position = Field(description="m, in the problem's position dimension (2 or 3)")
    velocity: Position | None = Field(None, description="m/s; default zero")
    radius: float | None = Field(None, gt=0.0)

    @field_validator("position", "velocity")
    @classmethod
    def _finite(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("values must be finite numbers")
        return v


class ObstacleUpdates(Message):
    """Put on graphmpc/@v1/<instance>/obstacles; applied at the next solve."""

    obstacles: list[ObstacleUpdate] = Field(min_length=1)


class SolveRequest(Message):
    """Query payload of graphmpc/@v1/<instance>/solve."""

    state: Components = Field(description="x0 per component")
    t: float = Field(0.0, description="s; the reference window starts here")
    obstacles: list[ObstacleUpdate] | None = Field(None, description="override for this solve")
    reference: list[Components] | None = Field(
        None, description="override: N+1 reference states, each keyed by component"
    )

    @field_validator("state")
    @classmethod
    def _finite(cls, v: Components) -> Components:
        return _finite_components(v)

    @field_validator("t")
    @classmethod
    def _finite_t(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("t must be finite")
        return v


class StateUpdate(SolveRequest):
    """Put on graphmpc/@v1/<instance>/state: the service solves and publishes a Plan."""

    seq: int = Field(0, ge=0, description="sender's counter, echoed in the Plan")


class ObstaclePrediction(Message):
    name: str
    shape: Literal["sphere", "cylinder"]
    radius: float
    margin: float = Field(description="largest CBF margin applied to it, m")
    positions: list[Position] = Field(description="predicted centre at x_0..x_N")


class ConstraintReport(Message):
    """A hard constraint's state after a solve (augmented Lagrangian, docs/constraints.md)."""

    name: str = Field(description="the named factor, as in residuals: vcbf[ball][7]")
    kind: str = Field(description="factor kind: control_bounds, cbf, vcbf, geofence, ...")
    violation: float = Field(ge=0.0, description="largest violation over its rows, own units")
    multiplier: float = Field(ge=0.0, description="largest multiplier magnitude over its rows")


class Solution(Message):
    """What one receding-horizon solve produced."""

    status: SolveStatus
    t: float
    controls: list[Components] = Field(description="u_0..u_{N-1}")
    states: list[Components] = Field(description="x_0..x_N")
    reference: list[Components] = Field(description="the reference window x^ref_0..x^ref_N")
    obstacles: list[ObstaclePrediction] = Field(default_factory=list)
    cost: float | None = Field(description="0.5 * sum of squared whitened residuals; null if NaN")
    iterations: int
    solve_ms: float
    residuals: dict[str, float] = Field(
        description="whitened residual norm per named factor, e.g. dynamics[3], vcbf[ball][7]"
    )
    constraints: list[ConstraintReport] = Field(
        default_factory=list, description="every hard constraint (hard: true), in factor order"
    )
    message: str = ""


class SolveReply(Solution):
    instance: str


class Plan(SolveReply):
    """Published on graphmpc/@v1/<instance>/plan after every solve: a StateUpdate's (its seq)
    and a solve query's (seq 0, published after the reply)."""

    seq: int = 0
    catalogue_id: str = Field(
        "",
        description="ProblemInfo.catalogue_id of the problem that produced it: a client "
        "re-reads ProblemInfo when it changes (a swap)",
    )


ErrorCode = Literal[
    "invalid_json",
    "invalid_request",
    "unknown_component",
    "non_finite",
    "not_unit_quaternion",
    "unknown_instance",
    "unknown_obstacle",
    "invalid_problem",
    "busy",
    "internal",
]


class ErrorReply(Message):
    code: ErrorCode
    message: str
    path: str | None = Field(None, description="dotted path to the offending field, e.g. state.p")


class VariableRef(Message):
    """One variable of the factor graph: a state component (x_step) or a control (u_step)."""

    component: str = Field(description="state component or control name")
    step: int = Field(ge=0)


class FactorInfo(Message):
    """One named factor of the compiled graph: what a client needs to draw the graph."""

    name: str = Field(description="as in Solution.residuals: dynamics[3], vcbf[ball][7]")
    kind: str = Field(description="factor kind: initial, dynamics, reference, cbf, ...")
    step: int = Field(ge=0, description="the horizon step it belongs to")
    variables: list[VariableRef] = Field(description="the variables it connects")
    hinge: bool = Field(description="an inequality: its residual is zero when satisfied")
    hard: bool = Field(False, description="enforced by the augmented Lagrangian (hard: true)")
    rows: tuple[int, int] = Field(description="[start, stop) of its rows in its step's residual")


class ProblemInfo(Message):
    """Reply to an empty query on graphmpc/@v1/<instance>/problem."""

    instance: str
    name: str
    yaml: str
    state: dict[str, str] = Field(description="component -> manifold")
    controls: dict[str, int] = Field(description="control -> dimension")
    steps: int
    dt: float
    factors: list[str] = Field(description="every named factor of the compiled graph")
    catalogue: list[FactorInfo] = Field(
        default_factory=list, description="every named factor with what it connects"
    )
    catalogue_id: str = Field("", description="hash of the catalogue; Plan carries the same")


class ProblemSwap(Message):
    """Query payload on graphmpc/@v1/<instance>/problem to replace the problem in force."""

    yaml: str


class Setpoint(Message):
    """What the MAVSDK bridge sent, published on graphmpc/@v1/<instance>/setpoint."""

    t: float
    roll_rate_deg_s: float = Field(description="FRD body rates, deg/s, as MAVSDK AttitudeRate")
    pitch_rate_deg_s: float
    yaw_rate_deg_s: float
    thrust: float = Field(ge=0.0, le=1.0, description="normalised 0..1")
    source: Literal["plan", "failsafe"] = "plan"


class Status(Message):
    """Published on graphmpc/@v1/<instance>/status by the bridge."""

    instance: str
    t: float
    state: Literal["starting", "streaming", "offboard", "failsafe", "stopped"]
    failsafe: Literal["hover", "hold", "land"] | None = None
    reason: str = ""
    tick_hz: float = 0.0
    solve_ms: float = 0.0
    tracking_error_m: float | None = None
    clearance_m: float | None = None
    constraint_violations: int = Field(
        0, ge=0, description="flown plans whose status was constraint_violation, since the start"
    )
