"""A SIMULATED PX4-like quadrotor that speaks MAVLink over UDP (pymavlink). It is not PX4.

No PX4 SITL is installable here, so the project ships this vehicle: it answers MAVSDK the way PX4
does where MAVSDK cares (heartbeat with PX4 custom modes, command acks, parameters, autopilot
version, telemetry at 50 Hz) and flies eq. (24) with drag through a first-order body-rate loop.
Offboard attitude-rate/attitude/position/velocity setpoints are flown as sent; HOLD, LAND and
TAKEOFF are flown by its own simple position controller; and like PX4 it drops out of OFFBOARD
into HOLD when setpoints stop for longer than COM_OF_LOSS_T.

Internally it lives in the plant's frames (world ENU, body FLU); it converts to NED/FRD only
when it talks MAVLink, since that is what PX4 speaks.
"""

from __future__ import annotations

import collections
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from schemas.problem import Problem, QuadrotorModel
from service.frames import enu_to_ned, flu_to_frd, frd_to_flu, ned_to_enu, quat_ned_frd_to_enu_flu
from service.sim.autopilot import (
    PX4_MODES,
    SUPPORTED_MODES,
    PositionController,
    px4_custom_mode,
    px4_mode_name,
    yaw_of,
)
from service.sim.params import Params
from service.sim.plant import QuadrotorPlant
from service.sim.rotation import (
    euler_to_matrix,
    log_so3,
    matrix_to_euler,
    matrix_to_quat,
    quat_to_matrix,
)

log = logging.getLogger("graphmpc.sim")

SIM_LABEL = "graphmpc SIMULATOR (not PX4)"
EARTH_RADIUS = 6_378_137.0
# PX4 SITL's default home (Zurich), so QGroundControl shows a familiar map.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
FORCE_DISARM_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that PX4 accepts in air
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)


def parse_endpoint(text: str) -> tuple[str, int]:
    """'HOST:PORT' (or 'udp://HOST:PORT') -> (host, port)."""
    s = text.split("://", 1)[-1]
    host, _, port = s.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


@dataclass
class Setpoint:
    """The latest offboard setpoint, already in ENU/FLU."""

    kind: str  # "rates" | "attitude" | "position"
    received: float  # monotonic s
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust: float = 0.0  # normalised 0..1
    R: np.ndarray | None = None
    p: np.ndarray | None = None
    v: np.ndarray | None = None
    yaw: float | None = None


class SimVehicle:
    """The simulated vehicle: start() runs it in a thread, stop() ends it.

    target: where MAVSDK listens (`udpin://...`); extra_targets: e.g. QGroundControl's
    127.0.0.1:14550. The vehicle also answers whoever sends to its own port (`port`).
    Start on the ground below `position` (ENU), or `airborne` hovering there, armed, in HOLD.
    """

    def __init__(
        self,
        model: QuadrotorModel,
        *,
        target: str = "127.0.0.1:14540",
        extra_targets: Sequence[str] = (),
        bind: str = "127.0.0.1:0",
        position: Sequence[float] = (0.0, 0.0, 0.0),
        yaw: float = 0.0,
        airborne: bool = False,
        rate_hz: float = 250.0,
        telemetry_hz: float = 50.0,
        com_of_loss_t: float = 1.0,
        rate_time_constant: float | None = 0.02,
        home: tuple[float, float, float] = DEFAULT_HOME,
        wind: Sequence[float] | None = None,
        noise_std: float = 0.0,
        seed: int = 0,
        sysid: int = 1,
    ) -> None:
        if rate_hz < 50:
            raise ValueError("rate_hz must be >= 50 (the plant is integrated at this rate)")
        self.model = model
        self.targets = [parse_endpoint(target), *(parse_endpoint(t) for t in extra_targets)]
        self._bind = parse_endpoint(bind)
        self.rate_hz = float(rate_hz)
        self.telemetry_hz = float(telemetry_hz)
        self.home = home
        self.sysid = sysid
        self.params = Params()
        self.params.values["COM_OF_LOSS_T"] = float(com_of_loss_t)
        self.params.values["MPC_THR_HOVER"] = float(model.hover_thrust)
        p0 = np.array(position, dtype=float)
        if not airborne:
            p0[2] = 0.0
        self.plant = QuadrotorPlant(
            model,
            R=euler_to_matrix(0.0, 0.0, yaw),
            p=p0,
            rate_time_constant=rate_time_constant,
            noise_std=noise_std,
            wind=list(wind) if wind is not None else None,
            seed=seed,
        )
        self.controller = PositionController(model.mass, model.gravity)
        self.mode = "HOLD"
        self.armed = airborne
        self.on_ground = not airborne
        self.hold_position = p0.copy()
        self.hold_yaw = yaw
        self.home_enu = np.array([p0[0], p0[1], 0.0])
        self.takeoff_target: np.ndarray | None = None
        self.setpoint: Setpoint | None = None
        self.setpoint_times: collections.deque[float] = collections.deque(maxlen=5000)
        # Setpoints whose content changed: MAVSDK's 20 Hz repeats do not count here.
        self.new_setpoint_times: collections.deque[float] = collections.deque(maxlen=5000)
        # Fault injection for tests: a muted estimator stops the attitude/position streams
        # while heartbeats and command acks keep flowing (a link that is up, data that is not).
        self.mute_telemetry = False
        self._last_setpoint_content: tuple | None = None
        self.events: list[tuple[float, str]] = []  # (monotonic s, text), for tests and logs
        self.thrust_n = model.mass * model.gravity if airborne else 0.0
        self._landed_since: float | None = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self._mav.robust_parsing = True
        self._peers: set[tuple[str, int]] = set()
        self._boot = time.monotonic()
        self.unknown_messages: collections.Counter[str] = collections.Counter()
        self.sim_time = 0.0

    # ---------------------------------------------------------------------------- lifecycle

    @classmethod
    def from_problem(cls, problem: Problem, **kw: object) -> SimVehicle:
        """A vehicle with the problem's mass, drag and hover thrust, under its initial position."""
        if not isinstance(problem.model, QuadrotorModel):
            raise ValueError(f"the simulator flies quadrotor problems, not {problem.model.type}")
        x0 = problem.initial_state
        R0 = quat_to_matrix(x0["R"])
        kw.setdefault("position", x0["p"])
        kw.setdefault("yaw", yaw_of(R0))
        return cls(problem.model, **kw)  # type: ignore[arg-type]

    @property
    def port(self) -> int:
        """The UDP port the vehicle receives on (bound at start())."""
        if self._sock is None:
            raise RuntimeError("not started")
        return self._sock.getsockname()[1]

    def start(self) -> SimVehicle:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(self._bind)
        sock.setblocking(False)
        self._sock = sock
        self._boot = time.monotonic()
        self._event(f"{SIM_LABEL} up on udp {self._bind[0]}:{self.port} -> {self.targets}")
        self._thread = threading.Thread(target=self._run, name="graphmpc-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------------ inspection

    def snapshot(self) -> dict[str, object]:
        """A consistent copy of what a test or a status line wants to know."""
        with self._lock:
            sp_age = None if self.setpoint is None else time.monotonic() - self.setpoint.received
            return {
                "mode": self.mode,
                "armed": self.armed,
                "on_ground": self.on_ground,
                "p": self.plant.p.tolist(),
                "v": self.plant.v.tolist(),
                "R": matrix_to_quat(self.plant.R).tolist(),
                "omega": self.plant.omega.tolist(),
                "thrust_n": self.thrust_n,
                "setpoint_kind": None if self.setpoint is None else self.setpoint.kind,
                "setpoint_age_s": sp_age,
                "setpoints": len(self.setpoint_times),
                "sim_time": self.sim_time,
            }

    def setpoint_rate(self, window_s: float = 2.0, *, distinct: bool = False) -> float:
        """Setpoint messages per second over the last window_s seconds; distinct=True counts
        only setpoints that differ from the one before (not MAVSDK's repeats)."""
        now = time.monotonic()
        with self._lock:
            times = self.new_setpoint_times if distinct else self.setpoint_times
            n = sum(1 for t in times if now - t <= window_s)
        return n / window_s

    def events_since(self, t0: float) -> list[str]:
        with self._lock:
            return [text for t, text in self.events if t >= t0]

    def wait_for(self, pred: Callable[[dict[str, object]], bool], timeout: float) -> bool:
        """Poll snapshot() until pred holds (True) or the timeout passes (False)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred(self.snapshot()):
                return True
            time.sleep(0.02)
        return pred(self.snapshot())

    # ------------------------------------------------------------------------ main loop

    def _run(self) -> None:
        dt = 1.0 / self.rate_hz
        now = time.monotonic()
        next_phys, next_tel, next_slow, next_hb = now, now, now, now
        while not self._stop.is_set():
            wait = max(0.0, min(next_phys, next_tel) - time.monotonic())
            try:
                ready, _, _ = select.select([self._sock], [], [], wait)
                if ready:
                    self._receive()
            except OSError:
                if self._stop.is_set():
                    break
                raise
            now = time.monotonic()
            steps = 0
            while now >= next_phys and steps < 10:
                self._physics(dt)
                next_phys += dt
                steps += 1
            if now - next_phys > 0.2:
                # The machine stalled; let simulated time slip rather than fast-forward.
                next_phys = now
            if now >= next_tel:
                self._send_fast_telemetry()
                next_tel = max(next_tel + 1.0 / self.telemetry_hz, now - 0.1)
            if now >= next_slow:
                self._send_slow_telemetry()
                next_slow = now + 0.2
            if now >= next_hb:
                self._send_heartbeat()
                next_hb = now + 1.0

    def _event(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        log.info("sim: %s", text)
        with self._lock:
            self.events.append((time.monotonic(), text))
        if self._sock is not None and self._thread is not None:
            self._send(self._mav.statustext_encode(severity, text[:50].encode()))

    # -------------------------------------------------------------------------- physics

    def _set_mode(self, mode: str, reason: str) -> None:
        if mode == self.mode:
            return
        old, self.mode = self.mode, mode
        if mode in ("HOLD", "POSCTL"):
            # PX4's Hold brakes and stays where it is when the mode starts.
            self.hold_position = self.plant.p.copy()
            if self.on_ground:
                self.hold_position[2] = 0.0
            self.hold_yaw = yaw_of(self.plant.R)
        if mode == "LAND":
            self.hold_position = self.plant.p.copy()
            self.hold_yaw = yaw_of(self.plant.R)
        self._event(f"mode {old} -> {mode} ({reason})")
        if self._thread is not None:
            self._send_heartbeat()

    def _set_armed(self, armed: bool, reason: str) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        if armed:
            self.home_enu = np.array([self.plant.p[0], self.plant.p[1], 0.0])
            self.hold_position = self.plant.p.copy()
            self.hold_yaw = yaw_of(self.plant.R)
        self._event(f"{'armed' if armed else 'disarmed'} ({reason})")
        if self._thread is not None:
            self._send_heartbeat()

    def _command(self) -> tuple[np.ndarray, float]:
        """Body rate (FLU) and thrust (N) the vehicle's controllers ask for in this mode."""
        plant, model = self.plant, self.model
        if not self.armed:
            return np.zeros(3), 0.0
        if self.mode == "OFFBOARD":
            sp = self.setpoint
            loss_t = float(self.params.values["COM_OF_LOSS_T"])
            if sp is None or time.monotonic() - sp.received > loss_t:
                # PX4's offboard-loss failsafe; without RC it holds position.
                self._set_mode("HOLD", f"failsafe: offboard setpoints lost > {loss_t:.2f} s")
                return self._command()
            hover_n = model.mass * model.gravity
            thrust_n = sp.thrust / model.hover_thrust * hover_n
            if sp.kind == "rates":
                return sp.omega.copy(), thrust_n
            if sp.kind == "attitude" and sp.R is not None:
                k = self.controller.gains.kp_att
                omega = np.clip(k * log_so3(plant.R.T @ sp.R), -3.0, 3.0) + sp.omega
                return omega, thrust_n
            yaw = sp.yaw if sp.yaw is not None else self.hold_yaw
            p_sp = None if sp.p is None else sp.p.copy()
            return self.controller(plant.R, plant.p, plant.v, p_sp, yaw, sp.v)
        if self.mode == "TAKEOFF" and self.takeoff_target is not None:
            tgt = self.takeoff_target
            if abs(plant.p[2] - tgt[2]) < 0.1:
                self._set_mode("HOLD", "takeoff altitude reached")
                return self._command()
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

    def _physics(self, dt: float) -> None:
        with self._lock:
            plant = self.plant
            omega, thrust_n = self._command()
            max_n = plant.mass * plant.gravity / self.model.hover_thrust  # thrust 1.0
            thrust_n = float(np.clip(thrust_n, 0.0, max_n))
            self.thrust_n = thrust_n
            if self.on_ground:
                lift = thrust_n * float(plant.R[2, 2])
                if lift <= plant.mass * plant.gravity:
                    self._rest_on_ground()
                    self._auto_disarm()
                    self.sim_time += dt
                    return
                self.on_ground = False
                self._landed_since = None
                self._event("liftoff")
            plant.step(omega, thrust_n, dt, substeps=1)
            self.sim_time += dt
            if plant.p[2] <= 0.0:
                speed = float(np.linalg.norm(plant.v))
                self.on_ground = True
                self._landed_since = time.monotonic()
                self._rest_on_ground()
                if speed > 3.0:
                    self._event(
                        f"hard ground contact at {speed:.1f} m/s", mavlink.MAV_SEVERITY_ERROR
                    )
                else:
                    self._event("touchdown")

    def _rest_on_ground(self) -> None:
        # Ground contact: no penetration, no sliding, level (the legs keep it so), yaw kept.
        p = self.plant
        p.p[2] = 0.0
        p.v[:] = 0.0
        p.omega[:] = 0.0
        p.R = euler_to_matrix(0.0, 0.0, yaw_of(p.R))

    def _auto_disarm(self) -> None:
        if not self.armed or self._landed_since is None or self.mode != "LAND":
            return
        if time.monotonic() - self._landed_since >= float(self.params.values["COM_DISARM_LAND"]):
            self._set_armed(False, "landed")
            self._set_mode("HOLD", "landed")

    # ------------------------------------------------------------------------ MAVLink out

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        if self._sock is None:
            return
        try:
            buf = msg.pack(self._mav)
        except Exception:  # noqa: BLE001 - a bad field must not kill the vehicle
            log.exception("sim: cannot pack %s", msg.get_type())
            return
        for addr in {*self.targets, *self._peers}:
            try:
                self._sock.sendto(buf, addr)
            except OSError:
                pass  # nobody listening there (yet): UDP, like PX4, does not care

    def _time_ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    def _send_heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in ("HOLD", "LAND", "TAKEOFF", "RTL"):
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif self.mode == "OFFBOARD":
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self._send(
            self._mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_PX4,
                base,
                px4_custom_mode(self.mode),
                status,
            )
        )

    def _ned_state(self) -> tuple[list[float], list[float], list[float], list[float], np.ndarray]:
        with self._lock:
            p = self.plant
            q_enu = matrix_to_quat(p.R)
            pos, vel = enu_to_ned(p.p), enu_to_ned(p.v)
            rates = flu_to_frd(p.omega)
            f_body = np.array([0.0, 0.0, self.thrust_n / p.mass]) - p.D @ p.R.T @ p.v / p.mass
            if self.on_ground:
                f_body = p.R.T @ np.array([0.0, 0.0, p.gravity])
        # Attitude of body FRD in NED; the conversion is its own inverse.
        q_ned = quat_ned_frd_to_enu_flu(q_enu)
        return pos, vel, q_ned, rates, np.array(flu_to_frd(f_body))

    def _send_fast_telemetry(self) -> None:
        if self.mute_telemetry:
            return
        t_ms = self._time_ms()
        pos, vel, q, rates, acc = self._ned_state()
        R_ned = quat_to_matrix(q)
        roll, pitch, yaw = matrix_to_euler(R_ned)
        m = self._mav
        self._send(m.attitude_quaternion_encode(t_ms, *q, *rates))
        self._send(m.attitude_encode(t_ms, roll, pitch, yaw, *rates))
        self._send(m.local_position_ned_encode(t_ms, *pos, *vel))
        lat, lon, alt = self._global(pos)
        hdg = int(math.degrees(yaw) % 360 * 100)
        self._send(
            m.global_position_int_encode(
                t_ms,
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                int(-pos[2] * 1000),
                *(int(round(x * 100)) for x in vel),
                hdg,
            )
        )
        mag = R_ned.T @ np.array([0.21, 0.01, 0.42])  # gauss, roughly Zurich's field
        pressure = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
        self._send(
            m.highres_imu_encode(t_ms * 1000, *acc, *rates, *mag, pressure, 0.0, alt, 20.0, 0x1FFF)
        )

    def _global(self, pos_ned: Sequence[float]) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self.home
        # Home is where the vehicle started; the local frame is the problem's world frame.
        north = pos_ned[0] - self.home_enu[1]
        east = pos_ned[1] - self.home_enu[0]
        lat = lat0 + math.degrees(north / EARTH_RADIUS)
        lon = lon0 + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - pos_ned[2]

    def _send_slow_telemetry(self) -> None:
        m = self._mav
        self._send(
            m.sys_status_encode(SENSORS, SENSORS, SENSORS, 200, 16200, 500, 90, 0, 0, 0, 0, 0, 0)
        )
        if self.on_ground:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.mode == "LAND":
            landed = mavlink.MAV_LANDED_STATE_LANDING
        elif self.mode == "TAKEOFF":
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        self._send(m.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_MC, landed))
        pos, vel, *_ = self._ned_state()
        lat, lon, alt = self._global(pos)
        speed = int(math.hypot(vel[0], vel[1]) * 100)
        self._send(
            m.gps_raw_int_encode(
                self._time_ms() * 1000, 3, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                80, 120, speed, 0, 12,
            )
        )  # fmt: skip
        self._send(
            m.battery_status_encode(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
                [4050] * 4 + [65535] * 6, 500, -1, -1, 90,
            )
        )  # fmt: skip
        self._send_home()

    def _send_home(self) -> None:
        h = self.home_enu
        home_ned = enu_to_ned(h)
        lat, lon, alt = self._global(home_ned)
        self._send(
            self._mav.home_position_encode(
                int(lat * 1e7), int(lon * 1e7), int(alt * 1000), *home_ned,
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            )
        )  # fmt: skip

    def _send_autopilot_version(self) -> None:
        self._send(
            self._mav.autopilot_version_encode(
                CAPABILITIES,
                (1 << 24) | (15 << 16) | (0 << 8) | 255,  # reports as PX4 v1.15.0 (release)
                0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x6772_6170_686D_7063,  # "graphmpc"
            )
        )  # fmt: skip

    def _ack(self, msg: mavlink.MAVLink_message, command: int, result: int) -> None:
        self._send(
            self._mav.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _param_value(self, name: str) -> None:
        names = self.params.names()
        self._send(
            self._mav.param_value_encode(
                name.encode(),
                self.params.wire_value(name),
                self.params.mav_type(name),
                len(names),
                names.index(name),
            )
        )

    # ------------------------------------------------------------------------- MAVLink in

    def _receive(self) -> None:
        assert self._sock is not None
        for _ in range(200):  # bounded: keep physics running even under a flood
            try:
                data, addr = self._sock.recvfrom(4096)
            except BlockingIOError:
                return
            except ConnectionRefusedError:
                continue
            self._peers.add(addr)
            try:
                msgs = self._mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - garbage on the wire is not fatal
                continue
            for msg in msgs:
                try:
                    self._handle(msg)
                except Exception:  # noqa: BLE001
                    log.exception("sim: handling %s", msg.get_type())

    def _for_me(self, msg: mavlink.MAVLink_message) -> bool:
        tgt = getattr(msg, "target_system", 0)
        comp = getattr(msg, "target_component", 0)
        return tgt in (0, self.sysid) and comp in (0, 1)

    def _handle(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind in ("HEARTBEAT", "BAD_DATA", "SYSTEM_TIME", "PING", "MANUAL_CONTROL"):
            return
        if not self._for_me(msg):
            return
        with self._lock:
            if kind == "SET_ATTITUDE_TARGET":
                self._on_attitude_target(msg)
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                self._on_position_target(msg)
            elif kind in ("COMMAND_LONG", "COMMAND_INT"):
                self._on_command(msg)
            elif kind == "SET_MODE":
                main = (msg.custom_mode >> 16) & 0xFF
                sub = (msg.custom_mode >> 24) & 0xFF
                self._request_mode(px4_mode_name(main, sub), "SET_MODE")
            elif kind == "TIMESYNC":
                if msg.tc1 == 0:
                    self._send(self._mav.timesync_encode(time.monotonic_ns(), msg.ts1))
            elif kind == "PARAM_REQUEST_LIST":
                for name in self.params.names():
                    self._param_value(name)
            elif kind == "PARAM_REQUEST_READ":
                self._on_param_read(msg)
            elif kind == "PARAM_SET":
                name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
                try:
                    self.params.set_from_wire(name, msg.param_value, msg.param_type)
                    self._event(f"param {name} = {self.params.values[name]}")
                    self._param_value(name)
                except KeyError:
                    log.info("sim: PARAM_SET of unknown %s ignored", name)
            else:
                self.unknown_messages[kind] += 1
                if self.unknown_messages[kind] == 1:
                    log.info("sim: ignoring %s", kind)

    def _on_param_read(self, msg: mavlink.MAVLink_message) -> None:
        names = self.params.names()
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._param_value(names[msg.param_index])
            return
        if name in self.params.values:
            self._param_value(name)
        # PX4 stays silent on unknown names; the requester times out.

    def _on_attitude_target(self, msg: mavlink.MAVLink_message) -> None:
        mask = msg.type_mask
        rates_frd = [
            0.0 if mask & 1 else msg.body_roll_rate,
            0.0 if mask & 2 else msg.body_pitch_rate,
            0.0 if mask & 4 else msg.body_yaw_rate,
        ]
        now = time.monotonic()
        sp = Setpoint(kind="rates", received=now, omega=np.array(frd_to_flu(rates_frd)))
        sp.thrust = float(np.clip(msg.thrust, 0.0, 1.0)) if not mask & 64 else 0.0
        if not mask & 128:
            sp.kind = "attitude"
            sp.R = quat_to_matrix(quat_ned_frd_to_enu_flu(msg.q))
        if not all(math.isfinite(x) for x in (*rates_frd, sp.thrust)):
            return  # PX4 drops non-finite setpoints
        self._accept_setpoint(sp, (tuple(rates_frd), sp.thrust, tuple(msg.q), mask))

    def _on_position_target(self, msg: mavlink.MAVLink_message) -> None:
        if msg.coordinate_frame not in (
            mavlink.MAV_FRAME_LOCAL_NED,
            mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
        ):
            return
        mask = msg.type_mask
        now = time.monotonic()
        sp = Setpoint(kind="position", received=now)
        if not mask & 0b111:
            sp.p = np.array(ned_to_enu([msg.x, msg.y, msg.z]))
        if not mask & 0b111000:
            sp.v = np.array(ned_to_enu([msg.vx, msg.vy, msg.vz]))
        if not mask & 1024 and math.isfinite(msg.yaw):
            sp.yaw = math.pi / 2 - msg.yaw
        if sp.p is None and sp.v is None:
            return
        self._accept_setpoint(sp, (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.yaw, mask))

    def _accept_setpoint(self, sp: Setpoint, content: tuple) -> None:
        self.setpoint = sp
        self.setpoint_times.append(sp.received)
        if content != self._last_setpoint_content:
            self._last_setpoint_content = content
            self.new_setpoint_times.append(sp.received)

    def _request_mode(self, mode: str | None, source: str) -> int:
        if mode is None or mode not in SUPPORTED_MODES:
            self._event(f"mode {mode} rejected: not supported by this simulator (no RC)")
            return mavlink.MAV_RESULT_DENIED
        if mode == "OFFBOARD":
            sp = self.setpoint
            loss_t = float(self.params.values["COM_OF_LOSS_T"])
            if sp is None or time.monotonic() - sp.received > loss_t:
                self._event(
                    "offboard rejected: no setpoints streaming", mavlink.MAV_SEVERITY_WARNING
                )
                return mavlink.MAV_RESULT_DENIED
        if mode == "TAKEOFF":
            if not self.armed:
                return mavlink.MAV_RESULT_DENIED
            alt = float(self.params.values["MIS_TAKEOFF_ALT"])
            self.takeoff_target = np.array([self.plant.p[0], self.plant.p[1], alt])
        self._set_mode(mode, source)
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_command(self, msg: mavlink.MAVLink_message) -> None:
        cmd = msg.command
        p1, p2, p3 = msg.param1, msg.param2, msg.param3
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 >= 0.5:
                self._set_armed(True, "command")
                self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            elif self.on_ground or int(round(p2)) == FORCE_DISARM_MAGIC:
                self._set_armed(False, "command")
                self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            else:
                self._event("disarm rejected: in air", mavlink.MAV_SEVERITY_WARNING)
                self._ack(msg, cmd, mavlink.MAV_RESULT_DENIED)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._ack(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)
                return
            mode = px4_mode_name(int(p2), int(p3))
            self._ack(msg, cmd, self._request_mode(mode, "DO_SET_MODE"))
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            if math.isfinite(msg.param7) and msg.param7 > self.home[2]:
                self.params.values["MIS_TAKEOFF_ALT"] = float(msg.param7 - self.home[2])
            self._ack(msg, cmd, self._request_mode("TAKEOFF", "NAV_TAKEOFF"))
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            self._ack(msg, cmd, self._request_mode("LAND", "NAV_LAND"))
        elif cmd in (
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ):
            wanted = int(p1) if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE else 148
            senders = {
                mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
                mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._send_home,
                mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
                mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_slow_telemetry,
                mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._send_slow_telemetry,
                mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._send_slow_telemetry,
                mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._send_fast_telemetry,
                mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_fast_telemetry,
                mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._send_fast_telemetry,
            }
            send = senders.get(wanted)
            self._ack(
                msg, cmd, mavlink.MAV_RESULT_ACCEPTED if send else mavlink.MAV_RESULT_UNSUPPORTED
            )
            if send:
                send()
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            self._send_home()
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            # Streams run at fixed rates (50 Hz / 5 Hz); accepting keeps MAVSDK happy.
            self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self.unknown_messages[f"COMMAND {cmd}"] += 1
            if self.unknown_messages[f"COMMAND {cmd}"] == 1:
                log.info("sim: unsupported command %s", cmd)
            self._ack(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)


__all__ = ["PX4_MODES", "SIM_LABEL", "SimVehicle", "parse_endpoint"]
