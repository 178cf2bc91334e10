"""Wire messages (JSON on Zenoh, encoding application/json) and the solver's Solution.

State values are keyed by the problem's component names: SO3 as a unit quaternion [w, x, y, z],
SE3 as [qw, qx, qy, qz, x, y, z], R<n> as n numbers. Controls are keyed by control names.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, field_validator

from schemas.common import MAX_MAGNITUDE

M = TypeVar("M", bound=BaseModel)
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
# How much of a solve a reply carries (SolveRequest.detail). Every level has every field (the
# JSON Schema's required ones): a lower level leaves the ones it drops empty.
Detail = Literal["first_control", "plan", "full"]
DETAILS: tuple[Detail, ...] = ("first_control", "plan", "full")
# statuses whose controls may be flown: the OK ones and a plan that bends a soft constraint
USABLE_STATUSES = (*OK_STATUSES, "constraint_violation")


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Inbound(Message):
    """Base of the messages a service receives. NaN/inf are refused by pydantic itself, and
    service/server/codec.py validates them in strict mode (`"t": "0.5"`, `"t": true`,
    `"p": ["2", 0, 1]` are errors; an integer where a float is expected is fine)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ObstacleUpdate(Inbound):
    """The obstacle's measured position and velocity at time t (constant-velocity prediction)."""

    name: str
    position: Position = Field(description="m, in the problem's position dimension (2 or 3)")
    velocity: Position | None = Field(None, description="m/s; default zero")
    radius: float | None = Field(None, gt=0.0)

    @field_validator("position", "velocity", "radius")
    @classmethod
    def _finite(cls, v: list[float] | float | None) -> list[float] | float | None:
        # the problem file's limit on its obstacles (schemas/common.py) holds for updates too
        for x in v if isinstance(v, list) else [] if v is None else [v]:
            if not math.isfinite(x):
                raise ValueError("values must be finite numbers")
            if abs(x) > MAX_MAGNITUDE:
                raise ValueError(f"{x!r} is beyond ±{MAX_MAGNITUDE:g} (the limit on every number)")
        return v


class ObstacleUpdates(Inbound):
    """Put on graphmpc/@v1/<instance>/obstacles; applied at the next solve."""

    obstacles: list[ObstacleUpdate] = Field(min_length=1)


class SolveRequest(Inbound):
    """Query payload of graphmpc/@v1/<instance>/solve."""

    state: Components = Field(description="x0 per component")
    t: float = Field(0.0, description="s; the reference window starts here")
    obstacles: list[ObstacleUpdate] | None = Field(None, description="override for this solve")
    reference: list[Components] | None = Field(
        None, description="override: N+1 reference states, each keyed by component"
    )
    detail: Detail = Field(
        "full",
        description="how much of the solve the reply carries. full: everything (a Solution). "
        "plan: controls u_0..u_{N-1} and states x_0..x_N, with status, t, cost, iterations, "
        "solve_ms, dynamics_defect(_step), message and catalogue_id; reference, obstacles, "
        "residuals and constraints left empty. first_control: as plan with controls = [u_0] and "
        "states empty. The plan published on .../plan is always full",
    )

    # No finiteness validators: Inbound's allow_inf_nan=False refuses NaN/inf in every float,
    # nested ones too, from JSON and Python alike (pydantic names the number: state.p[0]); a
    # Python validator after it never saw a non-finite value, and cost a solve query ~5 us.

    @field_validator("obstacles")
    @classmethod
    def _one_override_each(cls, v: list[ObstacleUpdate] | None) -> list[ObstacleUpdate] | None:
        # each names one of the problem's obstacles (the service also bounds their number by
        # the problem's): a repeated name is a mistake or an attempt to make the solve costly
        seen: set[str] = set()
        for u in v or []:
            if u.name in seen:
                raise ValueError(f"obstacle {u.name!r} is overridden more than once")
            seen.add(u.name)
        return v


class StateUpdate(SolveRequest):
    """Put on graphmpc/@v1/<instance>/state: the service solves and publishes a Plan."""

    seq: int = Field(0, ge=0, description="sender's counter, echoed in the Plan")
    detail: Literal["full"] = Field(
        "full", description="a state's answer is the Plan on .../plan, always full"
    )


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
    dynamics_defect: float | None = Field(
        None,
        description="the plan's largest dynamics defect max_k |x_{k+1} ⊟ step(x_k, u_k)|_inf in "
        "tangent units; null with no dynamics factor or a plan past float range",
    )
    dynamics_defect_step: int | None = Field(
        None, description="the step k of dynamics_defect (dynamics[k])"
    )
    message: str = ""
    catalogue_id: str = Field(
        "",
        description="ProblemInfo.catalogue_id of the compiled problem that computed it (set by "
        "the solver that solved, never looked up after the solve): a client re-reads "
        "ProblemInfo when it changes (a swap); empty for a solver no service labelled",
    )
    detail: Detail = Field(
        "full", description="the request's detail: what the empty fields of a lower level mean"
    )
    # In process only, never on the wire: what service/report.py needs to give a lower
    # detail's full form later (Solver.expand).
    _rest: Any = PrivateAttr(None)


class SolveReply(Solution):
    instance: str


class Plan(SolveReply):
    """Published on graphmpc/@v1/<instance>/plan after every solve: a StateUpdate's (its seq)
    and a solve query's (seq 0, published after the reply)."""

    seq: int = 0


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
    "limit_exceeded",
    "compile_timeout",
    "owned_by_bridge",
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
    group: str = Field(
        "",
        description="its family's row in a residual table, the name without its step: "
        "dynamics, vcbf[ball], geofence[2] (plane 2 of the problem's geofence)",
    )
    step: int = Field(ge=0, description="the horizon step it belongs to")
    variables: list[VariableRef] = Field(
        description="the variables its residual depends on; a control name stands for its "
        "block of u_step, the stacked control vector (one graph variable per step)"
    )
    hinge: bool = Field(description="an inequality: its residual is zero when satisfied")
    hard: bool = Field(False, description="enforced by the augmented Lagrangian (hard: true)")
    rows: tuple[int, int] = Field(
        description="[start, stop) of its rows in its graph factor: the step's stage factor "
        "(control_rate: its own factor)"
    )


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
    catalogue_id: str = Field(
        "",
        description="hash of the problem in force (its YAML and catalogue); Plan carries the "
        "same, so a client re-reads this when it changes",
    )
    path: list[list[float]] = Field(
        default_factory=list,
        description="the reference path as [t, position...] samples over its duration (a "
        "setpoint: its one point; none for a reference without a position)",
    )
    safety_radii: dict[str, float] = Field(
        default_factory=dict,
        description="per obstacle a cbf/vcbf factor covers: its radius plus the largest margin "
        "covering it, the distance the plan keeps its centre from the vehicle",
    )


RejectReason = Literal["malformed", "non_finite", "unusable", "implausible"]
REJECT_REASONS: tuple[RejectReason, ...] = ("malformed", "non_finite", "unusable", "implausible")


class NeighbourHeard(Message):
    """One neighbour a vehicle hears (NeighbourReport.neighbours)."""

    instance: str
    t_plan: float | None = Field(
        description="t of its latest believed plan (its plan clock); None: none believed yet"
    )
    stale: bool = Field(
        description="that plan is older than stale_after at this instance's last solve: it is "
        "extrapolated, its disc growing at speed_bound"
    )
    alive: bool = Field(
        description="its liveliness token is present (gone: dropped drop_after seconds later)"
    )
    slot: int | None = Field(
        description="the compiled barrier slot it holds now; None: not among the nearest"
    )


class NeighbourReport(Message):
    """Reply to an empty query on graphmpc/@v1/<instance>/neighbours: whom the instance hears
    and what it did with their plans since its problem was installed (docs/fleet.md)."""

    instance: str
    listening: bool = Field(description="the problem in force declares `neighbours:`")
    t: float | None = Field(description="t of the instance's last solve that read the slots")
    slots: int = Field(0, ge=0, description="barrier slots compiled per step")
    neighbours: list[NeighbourHeard] = Field(default_factory=list)
    accepted: int = Field(0, ge=0, description="plans believed")
    rejected: dict[RejectReason, int] = Field(
        default_factory=dict,
        description="plans ignored, by reason: malformed (not JSON, wrong shape), non_finite "
        "(NaN, inf), unusable (a diverged or invalid solve), implausible (faster than "
        "speed_bound, or ahead of this instance's clock)",
    )


class ProblemSwap(Inbound):
    """Query payload on graphmpc/@v1/<instance>/problem/swap to replace the problem in force."""

    yaml: str


class Setpoint(Message):
    """What the MAVSDK bridge sent, published on graphmpc/@v1/<instance>/setpoint."""

    t: float
    roll_rate_deg_s: float = Field(description="FRD body rates, deg/s, as MAVSDK AttitudeRate")
    pitch_rate_deg_s: float
    yaw_rate_deg_s: float
    thrust: float = Field(ge=0.0, le=1.0, description="normalised 0..1")
    source: Literal["plan", "playback", "attitude_hold", "failsafe"] = Field(
        "plan",
        description="plan: a fresh plan's first control; playback: the previous plan's control "
        "for now (a late or failed solve); attitude_hold: level at hover thrust, the previous "
        "plan too old; failsafe: the failsafe's level hover setpoint",
    )
    kind: Literal["rates", "attitude"] = Field(
        "rates", description="rates: the *_rate_deg_s fields; attitude: roll/pitch/yaw_deg"
    )
    roll_deg: float | None = Field(None, description="attitude setpoint (NED/FRD), deg")
    pitch_deg: float | None = None
    yaw_deg: float | None = None
    projected: bool = Field(
        False, description="the control was outside the problem's bounds and was clipped"
    )
    catalogue_id: str = Field(
        "",
        description="source plan/playback: the catalogue_id of the plan whose control this is; "
        "attitude_hold/failsafe: empty (no plan's control)",
    )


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
    max_dynamics_defect: float = Field(
        0.0,
        ge=0.0,
        description="the largest dynamics defect (Solution.dynamics_defect) of a flown plan, "
        "since the start",
    )
    projected: int = Field(
        0, ge=0, description="setpoints whose control was outside the bounds and was clipped"
    )
    deadline_misses: int = Field(0, ge=0, description="solves late for their tick, since the start")
    playback_ticks: int = Field(
        0, ge=0, description="ticks that flew the previous plan's control for the current time"
    )
    attitude_ticks: int = Field(
        0, ge=0, description="ticks that sent the level attitude (the previous plan too old)"
    )
    prepare_ms: float = Field(
        0.0,
        ge=0,
        description="the last real-time-iteration preparation between ticks, ms (not in solve_ms)",
    )
    prepared_solves: int = Field(
        0, ge=0, description="flown plans whose first iteration was prepared before the state"
    )


# ---------------------------------------------------------------- construction, not parsing

_SHAPES: dict[type[BaseModel], tuple[tuple[str, ...], frozenset[str], dict[str, Any]]] = {}


def _shape(cls: type[BaseModel]) -> tuple[tuple[str, ...], frozenset[str], dict[str, Any]]:
    """cls's field names in order, as a set, and the defaults that are plain values."""
    shape = _SHAPES.get(cls)
    if shape is None:
        fields = cls.model_fields
        plain = {k: f.default for k, f in fields.items() if not f.is_required()}
        defaults = {k: v for k, v in plain.items() if fields[k].default_factory is None}
        shape = _SHAPES[cls] = (tuple(fields), frozenset(fields), defaults)
    return shape


def construct(cls: type[M], values: dict[str, Any], private: dict | None = None) -> M:
    """cls.model_construct(**values) for values the service computed itself, without its loop
    over every field's aliases (microseconds a message, several times that on the cold cache a
    solve leaves): the same instance, its __dict__ in field order (its JSON's order), unknown
    keys ignored, its private attributes `private` (else their defaults). A missing field
    without a plain default goes to model_construct itself."""
    names, known, defaults = _shape(cls)
    if tuple(values) == names:  # every field, in order (as the service builds them)
        ordered, given = values, set(values)
    else:
        try:
            ordered = {k: values[k] if k in values else defaults[k] for k in names}
        except KeyError:
            return cls.model_construct(**values)
        given = known & values.keys()
    m = cls.__new__(cls)
    object.__setattr__(m, "__dict__", ordered)
    object.__setattr__(m, "__pydantic_fields_set__", given)
    object.__setattr__(m, "__pydantic_extra__", None)
    if private is None and cls.__private_attributes__:
        private = {k: v.get_default() for k, v in cls.__private_attributes__.items()}
    object.__setattr__(m, "__pydantic_private__", private)
    return m
