"""The setpoint math at the PX4 edge: solver control (FLU, newtons) -> MAVSDK setpoint (FRD,
deg/s, thrust 0..1), the control bounds projection, and the level hover attitude.

Pure functions and one frozen dataclass: no asyncio, no MAVSDK. This is the only place where the
solver's controls meet PX4's units (frames in service.frames).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from schemas.problem import Problem
from schemas.px4 import DEFAULT_HOVER_THRUST, HOW_TO_ADD, mapping_for
from service.bridge.mapping import SetpointMap
from service.frames import enu_to_ned, flu_to_frd

# A component outside its bound by more than this counts as projected (solver round-off does not).
PROJECTION_EPS = 1e-9


def thrust_to_normalised(thrust_n: float, mass: float, gravity: float, hover: float) -> float:
    """PX4's 0..1 thrust for a thrust in newtons, through the hover thrust (clipped)."""
    if not math.isfinite(thrust_n):
        raise ValueError("thrust is not finite")
    return float(min(1.0, max(0.0, thrust_n / (mass * gravity) * hover)))


def attitude_rate_setpoint(
    u: Mapping[str, Sequence[float]], mass: float, gravity: float, hover: float
) -> tuple[list[float], float]:
    """A solver control -> (FRD body rates in deg/s, normalised thrust), as AttitudeRate takes.

    u is {"omega": FLU rad/s, "thrust": [N]} (quadrotor) or {"omega", "acc": body specific
    force} (universal: only its body-z part is thrust). ValueError if anything is not finite.
    """
    omega = [float(x) for x in u["omega"]]
    if "thrust" in u:
        thrust_n = float(u["thrust"][0])
    else:
        thrust_n = mass * float(u["acc"][2])
    if len(omega) != 3 or not all(math.isfinite(x) for x in (*omega, thrust_n)):
        raise ValueError("control is not finite")
    rates_frd_deg = [math.degrees(x) for x in flu_to_frd(omega)]
    return rates_frd_deg, thrust_to_normalised(thrust_n, mass, gravity, hover)


Bounds = dict[str, tuple[list[float] | None, list[float] | None]]


def project_control(
    u: Mapping[str, Sequence[float]], bounds: Bounds
) -> tuple[dict[str, list[float]], bool]:
    """u clipped into the problem's control bounds, and whether any component had to move.

    A non-finite component is left as it is (the caller rejects it: clipping NaN would hide a
    failed solve behind a plausible control).
    """
    out: dict[str, list[float]] = {}
    moved = False
    for name, values in u.items():
        lo, hi = bounds.get(name, (None, None))
        row = [float(x) for x in values]
        for i, x in enumerate(row):
            if not math.isfinite(x):
                continue
            if lo is not None and i < len(lo) and x < lo[i]:
                moved |= lo[i] - x > PROJECTION_EPS
                row[i] = float(lo[i])
            elif hi is not None and i < len(hi) and x > hi[i]:
                moved |= x - hi[i] > PROJECTION_EPS
                row[i] = float(hi[i])
        out[name] = row
    return out, moved


@dataclass(frozen=True)
class RateSetpoint:
    """An offboard attitude-rate setpoint: FRD body rates, deg/s, and thrust 0..1."""

    rates_deg: tuple[float, float, float]
    thrust: float
    source: str = "plan"  # plan | playback
    projected: bool = False  # the control was outside its bounds and was clipped


@dataclass(frozen=True)
class AttitudeSetpoint:
    """An offboard attitude setpoint: roll/pitch/yaw in deg (NED/FRD), thrust 0..1."""

    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    thrust: float
    source: str = "attitude_hold"  # attitude_hold | failsafe


@dataclass(frozen=True)
class VelocityBodySetpoint:
    """An offboard body-velocity setpoint (PX4's rover and boat offboard input): FRD m/s and
    the yaw rate in deg/s, as MAVSDK's VelocityBodyYawspeed takes them."""

    forward: float
    right: float
    down: float
    yawspeed_deg: float
    source: str = "plan"  # plan | playback | attitude_hold (stop) | failsafe (stop)
    projected: bool = False


@dataclass(frozen=True)
class NedSetpoint:
    """An offboard world setpoint: a NED velocity (m/s) or position (m) and a heading (deg from
    north, NaN: keep it), as MAVSDK's VelocityNedYaw / PositionNedYaw take them. PX4's own
    position controller flies it."""

    kind: str  # velocity | position
    north: float
    east: float
    down: float
    yaw_deg: float
    source: str = "plan"
    projected: bool = False


Command = RateSetpoint | AttitudeSetpoint | VelocityBodySetpoint | NedSetpoint


@dataclass(frozen=True)
class Edge:
    """The vehicle constants the setpoint conversion needs."""

    mass: float
    gravity: float
    hover: float  # PX4's normalised hover thrust (MPC_THR_HOVER)
    bounds: Bounds = field(default_factory=dict)
    # The problem's px4 attitude_rate mapping; None: the presets' omega/thrust form above
    mapping: SetpointMap | None = None
    thrust_scale: float = 1.0  # a hover thrust given to the bridge over the mapping's own

    def rates(
        self,
        u: Mapping[str, Sequence[float]],
        source: str = "plan",
        x: Mapping[str, Sequence[float]] | None = None,
    ) -> RateSetpoint | VelocityBodySetpoint | NedSetpoint:
        """Control (at state x, if the mapping reads it) -> the mapping's setpoint (body rates,
        or a body velocity), projected into the bounds; ValueError if not finite."""
        clipped, moved = project_control(u, self.bounds)
        if self.mapping is not None and self.mapping.setpoint == "velocity_body":
            values = self.mapping(clipped, x)
            fwd, right, down = flu_to_frd([float(v) for v in values["velocity"]])
            yaw_rate = -math.degrees(float(values["yaw_rate"][0]))  # FLU z up -> FRD z down
            return VelocityBodySetpoint(fwd, right, down, yaw_rate, source, moved)
        if self.mapping is not None and self.mapping.setpoint in ("velocity_ned", "position_ned"):
            values = self.mapping(clipped, x)
            kind = self.mapping.setpoint.split("_")[0]
            n, e, d = enu_to_ned([float(v) for v in values[kind]])
            yaw = values.get("yaw")
            # ENU heading from east, counter-clockwise -> NED from north, clockwise
            yaw_deg = math.nan if yaw is None else 90.0 - math.degrees(float(yaw[0]))
            return NedSetpoint(kind, n, e, d, yaw_deg, source, moved)
        if self.mapping is None:
            rates, thrust = attitude_rate_setpoint(clipped, self.mass, self.gravity, self.hover)
        else:
            values = self.mapping(clipped, x)
            omega, t01 = values["body_rate"], float(values["thrust"][0]) * self.thrust_scale
            rates = [math.degrees(v) for v in flu_to_frd([float(w) for w in omega])]
            thrust = float(min(1.0, max(0.0, t01)))
        return RateSetpoint((rates[0], rates[1], rates[2]), thrust, source, moved)

    @property
    def ground(self) -> bool:
        """A vehicle flown by body velocity (a rover, a boat): its safe setpoint is a stop."""
        return self.mapping is not None and self.mapping.setpoint == "velocity_body"

    def level(
        self, yaw_deg: float, source: str = "attitude_hold"
    ) -> AttitudeSetpoint | VelocityBodySetpoint:
        """The safe setpoint: level attitude at hover thrust keeping the heading; for a
        vehicle flown by body velocity, standing still."""
        if self.ground:
            return VelocityBodySetpoint(0.0, 0.0, 0.0, 0.0, source)
        yaw = yaw_deg if math.isfinite(yaw_deg) else 0.0
        return AttitudeSetpoint(0.0, 0.0, yaw, self.hover, source)


def edge_from_problem(problem: Problem, hover_thrust: float | None = None) -> Edge:
    """The Edge of a problem's px4 mapping and controls (hover_thrust overrides the mapping's:
    the thrust is rescaled by their ratio). ValueError when the bridge cannot fly it."""
    refusal = px4_refusal(problem)
    if refusal is not None:
        raise ValueError(refusal)
    mapping = mapping_for(problem)
    assert mapping is not None
    own = float(getattr(mapping, "hover_thrust", DEFAULT_HOVER_THRUST))
    hover = float(hover_thrust or own)
    params = problem.expression_model.parameters
    mass = float(getattr(problem.model, "mass", params.get("m", 1.0)))  # type: ignore[arg-type]
    gravity = float(getattr(problem.model, "gravity", params.get("g", 9.81)))  # type: ignore[arg-type]
    bounds: Bounds = {
        name: (None if c.min is None else list(c.min), None if c.max is None else list(c.max))
        for name, c in problem.controls.items()
    }
    return Edge(mass, gravity, hover, bounds, SetpointMap(problem, mapping), hover / own)


# What the bridge reads back from PX4's telemetry: the solver's state must be exactly this.
TELEMETRY_STATE = {"R": "SO3", "p": "R3", "v": "R3"}


def telemetry_state(problem: Problem) -> str | None:
    """How the bridge builds the solver's state from PX4's telemetry: "rigid_body" (R, p, v),
    "planar_pose" (one SE2 pose: x, y and the heading), "point" (a 3-D position, and its
    velocity if the state has one: p: v), or None (it cannot)."""
    if problem.state == TELEMETRY_STATE:
        return "rigid_body"
    if len(problem.state) == 1 and list(problem.state.values()) == ["SE2"]:
        return "planar_pose"
    pos = problem.position
    if pos is not None and problem.state.get(pos) == "R3":
        vel = problem.velocity_component(pos)
        rest = set(problem.state) - {pos, vel}
        if not rest and (vel is None or problem.state[vel] == "R3"):
            return "point"
    return None


def px4_refusal(problem: Problem) -> str | None:
    """Why the bridge cannot fly `problem`, or None, saying what to do instead."""
    mapping = mapping_for(problem)
    if mapping is None:
        return (
            f"problem {problem.name}: no px4 mapping: the MAVSDK bridge sends one PX4 offboard "
            f"setpoint per tick, and model {problem.model.type!r} (controls "
            f"{', '.join(problem.controls)}) has none it implies; {HOW_TO_ADD}; or fly it "
            f"without PX4: `graphmpc run FILE` flies it in the in-process simulator"
        )
    flies = {
        "attitude_rate": ("rigid_body",),
        "velocity_body": ("planar_pose",),
        "velocity_ned": ("point", "rigid_body"),
        "position_ned": ("point", "rigid_body"),
    }
    if telemetry_state(problem) not in flies[mapping.setpoint]:
        return (
            f"problem {problem.name}: px4.setpoint {mapping.setpoint} with state "
            f"{{{', '.join(f'{k}: {v}' for k, v in problem.state.items())}}}: the MAVSDK bridge "
            f"flies attitude_rate setpoints of a state {{R: SO3, p: R3, v: R3}}, velocity_body "
            f"setpoints of a state that is one SE2 pose, and velocity_ned / position_ned "
            f"setpoints of a 3-D position (and its velocity), all read back from PX4's telemetry "
            f"(docs/px4.md); fly this model with `graphmpc run FILE` (the in-process simulator) "
            f"or `graphmpc bench FILE`"
        )
    if mapping.setpoint in ("velocity_ned", "position_ned"):
        field = mapping.setpoint.split("_")[0]
        if _shape_len(problem, getattr(mapping, field)) != 3:
            return (
                f"problem {problem.name}: px4.{field}: the bridge sends 3-D NED setpoints; "
                f"give all three ENU components (a 2-D one leaves the altitude to nobody)"
            )
    return None


def _shape_len(problem: Problem, source: object) -> int:
    from schemas import expressions as ex

    shape = ex.infer(ex.parse(source), problem.expression_kinds(with_ref=False))  # type: ignore[arg-type]
    return int(shape[0]) if shape else 1
