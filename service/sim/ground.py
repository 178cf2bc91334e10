"""A SIMULATED PX4-like ground vehicle (a rover) on MAVLink, for a problem flown by body
velocity (`px4: {setpoint: velocity_body}`) whose state is one SE2 pose. It is not PX4.

It shares the quadrotor simulator's link, encoder, parameters and message handler
(service.sim.commands) and differs where a ground vehicle does:

  * the plant is the problem's own dynamics (service.sim.model_plant: parameter overrides,
    current and actuator clipping included), always on the ground;
  * OFFBOARD flies the body-velocity setpoint the way PX4's rover velocity loop would: the
    controls whose mapped setpoint is closest to it (SetpointMap.controls_for);
  * HOLD, LAND and a disarmed vehicle stand still (the controls whose setpoint is zero);
    TAKEOFF is refused.

Offboard-loss (COM_OF_LOSS_T) switches to HOLD as on the quadrotor.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from schemas.problem import Problem
from schemas.px4 import mapping_for
from service.bridge.mapping import SetpointMap
from service.frames import enu_to_ned, flu_to_frd, quat_ned_frd_to_enu_flu
from service.rotations import euler_to_matrix, matrix_to_quat
from service.sim.commands import MessageHandler
from service.sim.encode import DEFAULT_HOME, Encoder, NedState
from service.sim.link import UdpLink
from service.sim.model_plant import Plant
from service.sim.params import Params
from service.sim.physics import StepClock
from service.sim.setpoints import Setpoint

log = logging.getLogger("graphmpc.sim")

GROUND_LABEL = "graphmpc SIMULATOR ground vehicle (not PX4)"
GROUND_MODES = ("HOLD", "OFFBOARD", "LAND", "POSCTL")


def flies_on_the_ground(problem: Problem) -> bool:
    """The problem is one this simulator flies: a velocity_body mapping, one SE2 pose."""
    mapping = mapping_for(problem)
    return (
        mapping is not None
        and mapping.setpoint == "velocity_body"
        and len(problem.state) == 1
        and list(problem.state.values()) == ["SE2"]
    )


class GroundModes:
    """Arming and PX4 modes for a ground vehicle: what the message handler asks of modes."""

    def __init__(self, vehicle: GroundVehicle) -> None:
        self.v = vehicle
        self.mode = "HOLD"
        self.armed = False

    def _report(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.v.event(text, severity)

    def set_mode(self, mode: str, reason: str) -> None:
        if mode != self.mode:
            old, self.mode = self.mode, mode
            self._report(f"mode {old} -> {mode} ({reason})")
            self.v.send_heartbeat()

    def streaming(self, sp: Setpoint | None, now: float) -> bool:
        return sp is not None and now - sp.received <= float(self.v.params.values["COM_OF_LOSS_T"])

    def request_mode(self, mode: str | None, source: str, sp: Setpoint | None, now: float) -> int:
        if mode not in GROUND_MODES:
            self._report(f"mode {mode} rejected: not supported by this ground vehicle")
            return mavlink.MAV_RESULT_DENIED
        if mode == "OFFBOARD" and not self.streaming(sp, now):
            self._report("offboard rejected: no setpoints streaming", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_DENIED
        self.set_mode(mode, source)  # type: ignore[arg-type]
        return mavlink.MAV_RESULT_ACCEPTED

    def request_arm(self, arm: bool, force: bool) -> int:
        if arm != self.armed:
            self.armed = arm
            self._report(f"{'armed' if arm else 'disarmed'} (command)")
            self.v.send_heartbeat()
        return mavlink.MAV_RESULT_ACCEPTED


class GroundVehicle:
    """start() runs it in a thread, stop() ends it; the same face as SimVehicle for `run`."""

    def __init__(
        self,
        problem: Problem,
        *,
        target: str = "127.0.0.1:14540",
        extra_targets: Sequence[str] = (),
        bind: str = "127.0.0.1:0",
        rate_hz: float = 50.0,
        telemetry_hz: float = 50.0,
        com_of_loss_t: float = 1.0,
        home: tuple[float, float, float] = DEFAULT_HOME,
        wind: Sequence[float] | None = None,
        parameters: dict[str, object] | None = None,
        sysid: int = 1,
    ) -> None:
        if not flies_on_the_ground(problem):
            raise ValueError(
                f"the ground simulator flies a velocity_body px4 mapping of one SE2 pose; "
                f"{problem.name} is not one (`graphmpc run FILE` flies it in-process)"
            )
        self.problem = problem
        self.component = next(iter(problem.state))
        # One RKMK4 step per 20 ms physics step: exact for a rover's held twist, and a quarter
        # of the bench's Python time (this shares its process' GIL with the solver).
        self.plant = Plant(problem, wind=wind, parameters=parameters, substeps=1)
        mapping = mapping_for(problem)
        assert mapping is not None
        self.mapping = SetpointMap(problem, mapping)
        self.sysid = sysid
        self.rate_hz, self.telemetry_hz = float(rate_hz), float(telemetry_hz)
        self.params = Params()
        self.params.values["COM_OF_LOSS_T"] = float(com_of_loss_t)
        self.link = UdpLink([target, *extra_targets], bind, sysid)
        self.encoder = Encoder(self.link, home)
        self.encoder.mav_type = mavlink.MAV_TYPE_GROUND_ROVER
        x, y = self.plant.x[self.component][:2]
        self.encoder.home_enu = np.array([x, y, 0.0])
        self.lock = threading.RLock()
        self.events: list[tuple[float, str]] = []
        self.setpoint: Setpoint | None = None
        self.setpoint_times: collections.deque[float] = collections.deque(maxlen=5000)
        self.unknown_messages: collections.Counter[str] = collections.Counter()
        self.modes = GroundModes(self)
        self._handler = MessageHandler(self)
        self.u = self._controls({"velocity": [0.0, 0.0, 0.0], "yaw_rate": [0.0]})
        self.sim_time = 0.0
        self.clock = StepClock(1.0 / self.rate_hz, time.monotonic())
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ state and views
    @property
    def mode(self) -> str:
        return self.modes.mode

    @property
    def armed(self) -> bool:
        return self.modes.armed

    @property
    def on_ground(self) -> bool:
        return True

    @property
    def port(self) -> int:
        return self.link.port

    def snapshot(self) -> dict[str, object]:
        with self.lock:
            pose = self.plant.x[self.component]
            return {
                "mode": self.mode,
                "armed": self.armed,
                "on_ground": True,
                "p": [float(pose[0]), float(pose[1]), 0.0],
                "yaw": float(pose[2]),
                "sim_time": self.sim_time,
                "setpoints": len(self.setpoint_times),
                "clipped": self.plant.clipped,
                "setpoint_kind": None if self.setpoint is None else self.setpoint.kind,
                "slipped_s": self.clock.slipped_s,
            }

    def setpoint_rate(self, window_s: float = 2.0) -> float:
        """Setpoint messages per second over the last window_s seconds."""
        now = time.monotonic()
        with self.lock:
            return sum(1 for t in self.setpoint_times if now - t <= window_s) / window_s

    def events_since(self, t0: float) -> list[str]:
        with self.lock:
            return [text for t, text in self.events if t >= t0]

    def event(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        level = logging.WARNING if severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
        log.log(level, "sim: %s", text)
        with self.lock:
            self.events.append((time.monotonic(), text))
        if self.link.is_open and self._thread is not None:
            self.encoder.statustext(severity, text)

    # ------------------------------------------------------------------------ lifecycle
    def start(self) -> GroundVehicle:
        self.link.open()
        self.encoder.boot = time.monotonic()
        self.event(
            f"{GROUND_LABEL} up on udp {self.link.bind[0]}:{self.port} -> {self.link.targets}"
        )
        self.clock.next_t = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="graphmpc-sim-ground", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.link.close()

    # ------------------------------------------------------------ what the handler calls
    def accept_setpoint(self, sp: Setpoint, content: tuple) -> None:
        self.setpoint = sp
        self.setpoint_times.append(sp.received)

    def on_armed(self) -> None:
        x, y = self.plant.x[self.component][:2]
        self.encoder.home_enu = np.array([x, y, 0.0])

    def send_heartbeat(self) -> None:
        if self.link.is_open and self._thread is not None:
            self.encoder.heartbeat(self.mode, self.armed)

    def send_fast_telemetry(self) -> None:
        with self.lock:
            s = self._ned_state()
        self.encoder.fast(s)

    def send_slow_telemetry(self) -> None:
        with self.lock:
            s = self._ned_state()
        self.encoder.slow(s, mavlink.MAV_LANDED_STATE_ON_GROUND)

    # --------------------------------------------------------------------------- physics
    def _controls(self, target: dict[str, Sequence[float]]) -> np.ndarray:
        x = self.plant.state()
        return self.mapping.controls_for(target, x, self.plant.u_min, self.plant.u_max)

    def _command(self, now: float) -> np.ndarray:
        """The controls this mode asks for: the offboard setpoint's, else standing still."""
        modes, sp = self.modes, self.setpoint
        stand = {"velocity": [0.0, 0.0, 0.0], "yaw_rate": [0.0]}
        if not modes.armed:
            return self._controls(stand)
        if modes.mode == "OFFBOARD":
            if sp is None or not modes.streaming(sp, now):
                loss = float(self.params.values["COM_OF_LOSS_T"])
                modes.set_mode("HOLD", f"failsafe: offboard setpoints lost > {loss:.2f} s")
                return self._controls(stand)
            if sp.kind == "velocity_body":
                return self._controls({"velocity": sp.v, "yaw_rate": [sp.yaw_rate or 0.0]})  # type: ignore[dict-item]
        return self._controls(stand)

    def _ned_state(self) -> NedState:
        pose = self.plant.x[self.component]
        twist = self.plant.dynamics(self.plant.x, self.u, self.sim_time)[self.component]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        v_world = [c * twist[0] - s * twist[1], s * twist[0] + c * twist[1], 0.0]
        q_enu = matrix_to_quat(euler_to_matrix(0.0, 0.0, float(pose[2])))
        return NedState(
            pos=enu_to_ned([float(pose[0]), float(pose[1]), 0.0]),
            vel=enu_to_ned(v_world),
            q=quat_ned_frd_to_enu_flu(q_enu),  # its own inverse
            rates=flu_to_frd([0.0, 0.0, float(twist[2])]),
            acc=flu_to_frd([0.0, 0.0, 9.81]),  # at rest on the ground: the reaction to gravity
        )

    def _run(self) -> None:
        now = time.monotonic()
        next_tel, next_slow, next_hb = now, now, now
        while not self._stop.is_set():
            now = time.monotonic()
            wait = min(self.clock.until_next(now), max(0.0, next_tel - now))
            if self.link.wait_readable(wait):
                self.link.receive(self._handler.handle)
            if self._stop.is_set():
                break
            now = time.monotonic()
            for _ in range(self.clock.due(now)):
                with self.lock:
                    self.u = self._command(time.monotonic())
                    self.plant.step(self.u, self.clock.dt)
                    self.sim_time += self.clock.dt
            if now >= next_tel:
                self.send_fast_telemetry()
                next_tel = max(next_tel + 1.0 / self.telemetry_hz, now - 0.1)
            if now >= next_slow:
                self.send_slow_telemetry()
                next_slow = now + 0.2
            if now >= next_hb:
                self.send_heartbeat()
                next_hb = now + 1.0
