"""The simulated vehicle's mode machine: arming, PX4 flight modes, and what each mode flies.

Modes follow PX4 where MAVSDK can tell: OFFBOARD is entered only while setpoints stream and is
left for HOLD when they stop for COM_OF_LOSS_T (PX4's offboard-loss failsafe without RC); HOLD,
LAND and TAKEOFF are flown by the vehicle's own position controller; manual modes are refused
(no RC). Disarming in the air is refused unless forced. Everything is ENU/FLU.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from schemas.problem import QuadrotorModel
from service.manifolds import log_so3
from service.sim.autopilot import SUPPORTED_MODES, PositionController, yaw_of
from service.sim.params import Params
from service.sim.plant import QuadrotorPlant
from service.sim.setpoints import Setpoint

# (text, MAV_SEVERITY) -> None: where the machine reports what it did
Report = Callable[[str, int], None]
MAX_ATTITUDE_RATE = 3.0  # rad/s the attitude loop may ask for (PX4's MC_*RATE_MAX is ~3.8)


class ModeMachine:
    """Arming state, flight mode and the body-rate/thrust command each mode produces."""

    def __init__(
        self,
        model: QuadrotorModel,
        plant: QuadrotorPlant,
        params: Params,
        *,
        airborne: bool,
        yaw: float,
        report: Report,
        changed: Callable[[], None],
    ) -> None:
        self.model = model
        self.plant = plant
        self.params = params
        self.controller = PositionController(model.mass, model.gravity)
        self._report = report
        self._changed = changed  # a heartbeat goes out at once on a mode or arming change
        self.mode = "HOLD"
        self.armed = airborne
        self.on_ground = not airborne
        p0 = plant.p.copy()
        self.hold_position = p0.copy()
        self.hold_yaw = yaw
        self.home_enu = np.array([p0[0], p0[1], 0.0])
        self.takeoff_target: np.ndarray | None = None

    # -------------------------------------------------------------------------- transitions

    def set_mode(self, mode: str, reason: str) -> None:
        if mode == self.mode:
            return
        old, self.mode = self.mode, mode
        if mode in ("HOLD", "POSCTL", "LAND"):
            # PX4's Hold brakes and stays where it is when the mode starts; Land descends there.
            self.hold_position = self.plant.p.copy()
            if self.on_ground and mode != "LAND":
                self.hold_position[2] = 0.0
            self.hold_yaw = yaw_of(self.plant.R)
        self._report(f"mode {old} -> {mode} ({reason})", mavlink.MAV_SEVERITY_INFO)
        self._changed()

    def set_armed(
        self, armed: bool, reason: str, severity: int = mavlink.MAV_SEVERITY_INFO
    ) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        if armed:
            # In place: the telemetry encoder shares this array.
            self.home_enu[:] = (self.plant.p[0], self.plant.p[1], 0.0)
            self.hold_position = self.plant.p.copy()
            self.hold_yaw = yaw_of(self.plant.R)
        self._report(f"{'armed' if armed else 'disarmed'} ({reason})", severity)
        self._changed()

    def _offboard_loss_t(self) -> float:
        return float(self.params.values["COM_OF_LOSS_T"])

    def streaming(self, sp: Setpoint | None, now: float) -> bool:
        """Setpoints are arriving (the last one is younger than COM_OF_LOSS_T)."""
        return sp is not None and now - sp.received <= self._offboard_loss_t()

    def request_mode(self, mode: str | None, source: str, sp: Setpoint | None, now: float) -> int:
        """A mode change asked over MAVLink; the MAV_RESULT to acknowledge it with."""
        if mode is None or mode not in SUPPORTED_MODES:
            self._report(
                f"mode {mode} rejected: not supported by this simulator (no RC)",
                mavlink.MAV_SEVERITY_INFO,
            )
            return mavlink.MAV_RESULT_DENIED
        if mode == "OFFBOARD" and not self.streaming(sp, now):
            self._report("offboard rejected: no setpoints streaming", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_DENIED
        if mode == "TAKEOFF":
            if not self.armed:
                return mavlink.MAV_RESULT_DENIED
            alt = float(self.params.values["MIS_TAKEOFF_ALT"])
            self.takeoff_target = np.array([self.plant.p[0], self.plant.p[1], alt])
        self.set_mode(mode, source)
        return mavlink.MAV_RESULT_ACCEPTED

    def request_arm(self, arm: bool, force: bool) -> int:
        """ARM_DISARM: arming is accepted; disarming in the air only when forced."""
        if arm:
            self.set_armed(True, "command")
            return mavlink.MAV_RESULT_ACCEPTED
        if self.on_ground or force:
            self.set_armed(False, "command")
            return mavlink.MAV_RESULT_ACCEPTED
        self._report("disarm rejected: in air", mavlink.MAV_SEVERITY_WARNING)
        return mavlink.MAV_RESULT_DENIED

    # ------------------------------------------------------------------------------ command

    def command(self, sp: Setpoint | None, now: float) -> tuple[np.ndarray, float]:
        """Body rate (FLU rad/s) and thrust (N) the vehicle's controllers ask for in this mode."""
        plant = self.plant
        if not self.armed:
            return np.zeros(3), 0.0
        if self.mode == "OFFBOARD":
            if sp is None or not self.streaming(sp, now):
                # PX4's offboard-loss failsafe; without RC it holds position.
                loss_t = self._offboard_loss_t()
                self.set_mode("HOLD", f"failsafe: offboard setpoints lost > {loss_t:.2f} s")
                return self.command(sp, now)
            return self._offboard(sp)
        if self.mode == "TAKEOFF" and self.takeoff_target is not None:
            tgt = self.takeoff_target
            if abs(plant.p[2] - tgt[2]) < 0.1:
                self.set_mode("HOLD", "takeoff altitude reached")
                return self.command(sp, now)
            speed = float(self.params.values["MPC_TKO_SPEED"])
            climb = float(np.clip(1.2 * (tgt[2] - plant.p[2]), -speed, speed))
            p_sp = np.array([tgt[0], tgt[1], plant.p[2]])
            return self.controller(plant.R, plant.p, plant.v, p_sp, self.hold_yaw, [0, 0, climb])
        if self.mode == "LAND":
            speed = float(self.params.values["MPC_LAND_SPEED"])
            p_sp = np.array([self.hold_position[0], self.hold_position[1], plant.p[2]])
            return self.controller(plant.R, plant.p, plant.v, p_sp, self.hold_yaw, [0, 0, -speed])
        # HOLD / POSCTL (no sticks): hold the captured position.
        if self.on_ground and self.hold_position[2] <= 0.05:
            return np.zeros(3), 0.0  # armed on the ground in Hold: motors idle
        return self.controller(plant.R, plant.p, plant.v, self.hold_position, self.hold_yaw)

    def _offboard(self, sp: Setpoint) -> tuple[np.ndarray, float]:
        plant, model = self.plant, self.model
        thrust_n = sp.thrust / model.hover_thrust * model.mass * model.gravity
        if sp.kind == "rates":
            return sp.omega.copy(), thrust_n
        if sp.kind == "attitude" and sp.R is not None:
            # PX4's attitude loop: a P controller on the attitude error, rates feed-forward.
            k = self.controller.gains.kp_att
            err = log_so3(plant.R.T @ sp.R)
            omega = np.clip(k * err, -MAX_ATTITUDE_RATE, MAX_ATTITUDE_RATE) + sp.omega
            return omega, thrust_n
        if sp.kind == "velocity_body":
            # PX4's body frame for velocities is the heading's (yaw-rotated, level) frame.
            yaw = yaw_of(plant.R)
            c, s = np.cos(yaw), np.sin(yaw)
            v = np.array([c * sp.v[0] - s * sp.v[1], s * sp.v[0] + c * sp.v[1], sp.v[2]])
            return self.controller(plant.R, plant.p, plant.v, None, yaw, v)  # type: ignore[index]
        yaw = sp.yaw if sp.yaw is not None else self.hold_yaw
        p_sp = None if sp.p is None else sp.p.copy()
        return self.controller(plant.R, plant.p, plant.v, p_sp, yaw, sp.v)
