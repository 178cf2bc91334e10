"""A SIMULATED PX4-like quadrotor that speaks MAVLink over UDP (pymavlink). It is not PX4.

No PX4 SITL is installable here, so the project ships this vehicle: it answers MAVSDK the way PX4
does where MAVSDK cares (heartbeat with PX4 custom modes, command acks, parameters, autopilot
version, telemetry at 50 Hz) and flies eq. (24) with drag through a first-order body-rate loop.
The pieces, one module each in service/sim/:

    link.py       the UDP socket and MAVLink framing        encode.py    what it sends (NED/FRD)
    commands.py   what it does with what it receives        setpoints.py offboard setpoint decoding
    modes.py      arming, flight modes, what each flies     physics.py   fixed-step stepping,
    plant.py      the integrated equations                               land/failure detectors

This module runs them in one thread: serve the link, integrate due fixed steps, send telemetry.
Internally it lives in the plant's frames (world ENU, body FLU).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from schemas.model import PRESET_STATE
from schemas.problem import Problem, QuadrotorModel
from schemas.px4 import mapping_for
from service.rotations import euler_to_matrix, matrix_to_quat, quat_to_matrix
from service.sim.autopilot import PX4_MODES, yaw_of
from service.sim.commands import MessageHandler
from service.sim.encode import DEFAULT_HOME, Encoder, landed_state, ned_state
from service.sim.link import UdpLink, parse_endpoint
from service.sim.modes import ModeMachine
from service.sim.params import Params
from service.sim.physics import (
    HARD_CONTACT_SPEED,
    TRACE_FIELDS,
    FailureDetector,
    LandDetector,
    StepClock,
    step_plant,
    trace_row,
)
from service.sim.plant import QuadrotorPlant
from service.sim.setpoints import Setpoint

log = logging.getLogger("graphmpc.sim")


def simulated_model(problem: Problem) -> QuadrotorModel | None:
    """The eq. (24) model this simulator integrates, when it is the problem's own: the
    quadrotor preset, or an expression model whose dynamics are the preset's expansion (same
    expressions over parameters m, g, D), mapped to PX4 as the preset is; else None."""
    if isinstance(problem.model, QuadrotorModel):
        return problem.model
    mapping = mapping_for(problem)
    spec = problem.expression_model
    params = spec.parameters
    if mapping is None or mapping.setpoint != "attitude_rate" or problem.model.type != "expression":
        return None
    try:
        candidate = QuadrotorModel(
            type="quadrotor",
            mass=params["m"],  # type: ignore[arg-type]
            gravity=params["g"],  # type: ignore[arg-type]
            drag=params.get("D", [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
            hover_thrust=mapping.hover_thrust,
        )
    except (KeyError, ValueError):
        return None
    same = {c: "".join(f.split()) for c, f in candidate.expression().dynamics.items()}
    mine = {c: "".join(str(f).split()) for c, f in spec.dynamics.items()}
    return candidate if mine == same and problem.state == PRESET_STATE["quadrotor"] else None


SIM_LABEL = "graphmpc SIMULATOR (not PX4)"
BEHIND_WARNING_PERIOD_S = 1.0  # at most one "behind real time" warning per period


class SimVehicle:
    """The simulated vehicle: start() runs it in a thread, stop() ends it.

    target: where MAVSDK listens (`udpin://...`); extra_targets: e.g. QGroundControl's
    127.0.0.1:14550. The vehicle also answers whoever sends to its own port (`port`).
    Start on the ground below `position` (ENU), or `airborne` hovering there, armed, in HOLD.
    The plant advances in fixed steps of 1/rate_hz; a late wake-up catches up at most
    max_substeps steps at a time and max_lag_s in all (beyond, simulated time slows, with a
    warning). trace_s > 0 keeps that many seconds of per-step records (trace_records()).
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
        max_substeps: int = 10,
        max_lag_s: float = 0.1,
        trace_s: float = 0.0,
    ) -> None:
        if rate_hz < 50:
            raise ValueError("rate_hz must be >= 50 (the plant is integrated at this rate)")
        self.model = model
        self.rate_hz = float(rate_hz)
        self.telemetry_hz = float(telemetry_hz)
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
        self.link = UdpLink([target, *extra_targets], bind, sysid)
        self.targets = self.link.targets
        self.encoder = Encoder(self.link, home)
        self.lock = threading.RLock()
        self.events: list[tuple[float, str]] = []  # (monotonic s, text), for tests and logs
        self.modes = ModeMachine(
            model,
            self.plant,
            self.params,
            airborne=airborne,
            yaw=yaw,
            report=self.event,
            changed=self.send_heartbeat,
        )
        self.encoder.home_enu = self.modes.home_enu
        self.land_detector = LandDetector()
        self.failure_detector = FailureDetector()
        self.land_detector.flown = airborne
        self.clock = StepClock(
            1.0 / self.rate_hz, time.monotonic(), max_substeps=max_substeps, max_lag_s=max_lag_s
        )
        self.setpoint: Setpoint | None = None
        self.setpoint_times: collections.deque[float] = collections.deque(maxlen=5000)
        # Setpoints whose content changed: MAVSDK's 20 Hz repeats do not count here.
        self.new_setpoint_times: collections.deque[float] = collections.deque(maxlen=5000)
        self._last_setpoint_content: tuple | None = None
        # Fault injection for tests: a muted estimator stops the attitude/position streams
        # while heartbeats and command acks keep flowing (a link that is up, data that is not).
        self.mute_telemetry = False
        self.thrust_n = model.mass * model.gravity if airborne else 0.0
        self.unknown_messages: collections.Counter[str] = collections.Counter()
        self.sim_time = 0.0
        self.max_burst = 0  # most steps integrated in one wake-up
        self._trace: collections.deque[tuple] = collections.deque(
            maxlen=max(1, int(trace_s * self.rate_hz))
        )
        self._tracing = trace_s > 0
        self._handler = MessageHandler(self)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._warned_behind = -1e9

    # ------------------------------------------------------------ state the modes own

    @property
    def mode(self) -> str:
        return self.modes.mode

    @property
    def armed(self) -> bool:
        return self.modes.armed

    @property
    def on_ground(self) -> bool:
        return self.modes.on_ground

    # ---------------------------------------------------------------------- lifecycle

    @classmethod
    def from_problem(
        cls, problem: Problem, model: QuadrotorModel | None = None, **kw: object
    ) -> SimVehicle:
        """A vehicle with the problem's mass, drag and hover thrust (or `model`'s: a plant that
        differs from the solver's), under its initial position."""
        own = simulated_model(problem)
        if own is None:
            raise ValueError(
                f"the MAVLink simulator flies multicopters whose model is eq. (24) (the "
                f"quadrotor preset, or its expansion as in problems/quadrotor_expression.yaml) "
                f"and, on the ground, one SE2 pose with a `px4: {{setpoint: velocity_body}}` "
                f"block (docs/px4.md); not {problem.name}. `graphmpc run FILE` flies any model "
                f"(in-process where the MAVLink simulator cannot)"
            )
        x0 = problem.initial_state
        R0 = quat_to_matrix(x0["R"])
        kw.setdefault("position", x0["p"])
        kw.setdefault("yaw", yaw_of(R0))
        return cls(model or own, **kw)  # type: ignore[arg-type]

    @property
    def port(self) -> int:
        """The UDP port the vehicle receives on (bound at start())."""
        return self.link.port

    def start(self) -> SimVehicle:
        self.link.open()
        self.encoder.boot = time.monotonic()
        self.event(f"{SIM_LABEL} up on udp {self.link.bind[0]}:{self.port} -> {self.targets}")
        self.clock.next_t = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="graphmpc-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.link.close()

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -------------------------------------------------------------------- inspection

    def snapshot(self) -> dict[str, object]:
        """A consistent copy of what a test or a status line wants to know."""
        with self.lock:
            sp = self.setpoint
            return {
                "mode": self.mode,
                "armed": self.armed,
                "on_ground": self.on_ground,
                "p": self.plant.p.tolist(),
                "v": self.plant.v.tolist(),
                "R": list(matrix_to_quat(self.plant.R)),
                "omega": self.plant.omega.tolist(),
                "thrust_n": self.thrust_n,
                "setpoint_kind": None if sp is None else sp.kind,
                "setpoint_age_s": None if sp is None else time.monotonic() - sp.received,
                "setpoints": len(self.setpoint_times),
                "sim_time": self.sim_time,
                "slipped_s": self.clock.slipped_s,
                "max_burst": self.max_burst,
            }

    def setpoint_rate(self, window_s: float = 2.0, *, distinct: bool = False) -> float:
        """Setpoint messages per second over the last window_s seconds; distinct=True counts
        only setpoints that differ from the one before (not MAVSDK's repeats)."""
        now = time.monotonic()
        with self.lock:
            times = self.new_setpoint_times if distinct else self.setpoint_times
            n = sum(1 for t in times if now - t <= window_s)
        return n / window_s

    def events_since(self, t0: float) -> list[str]:
        with self.lock:
            return [text for t, text in self.events if t >= t0]

    def wait_for(self, pred: Callable[[dict[str, object]], bool], timeout: float) -> bool:
        """Poll snapshot() until pred holds (True) or the timeout passes (False)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred(self.snapshot()):
                return True
            time.sleep(0.02)
        return pred(self.snapshot())

    def trace_records(self) -> list[dict[str, object]]:
        """The per-step trace (trace_s > 0): one dict of TRACE_FIELDS per integrated step."""
        with self.lock:
            return [dict(zip(TRACE_FIELDS, r, strict=True)) for r in self._trace]

    # --------------------------------------------------------------------- main loop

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
            slips = self.clock.slips
            n = self.clock.due(now)
            if self.clock.slips != slips:
                self._warn_behind(now)
            # A long catch-up comes in bursts of max_substeps with the link served in between,
            # so setpoints that arrived meanwhile are flown and telemetry keeps flowing.
            lag = self.clock.lag(now)
            for _ in range(n):
                self._physics(self.clock.dt, n, lag)
            self.max_burst = max(self.max_burst, n)
            if now >= next_tel:
                self.send_fast_telemetry()
                next_tel = max(next_tel + 1.0 / self.telemetry_hz, now - 0.1)
            if now >= next_slow:
                self.send_slow_telemetry()
                next_slow = now + 0.2
            if now >= next_hb:
                self.send_heartbeat()
                next_hb = now + 1.0

    def _warn_behind(self, now: float) -> None:
        if now - self._warned_behind < BEHIND_WARNING_PERIOD_S:
            return
        self._warned_behind = now
        text = (
            f"behind real time (CPU starved): simulation slowed, "
            f"{self.clock.slipped_s:.2f} s skipped in total"
        )
        self.event(text, mavlink.MAV_SEVERITY_WARNING)

    def event(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """Log it (warnings and worse as warnings), keep it, and send it as a STATUSTEXT."""
        level = logging.WARNING if severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
        log.log(level, "sim: %s", text)
        with self.lock:
            self.events.append((time.monotonic(), text))
        if self.link.is_open and self._thread is not None:
            self.encoder.statustext(severity, text)

    # ----------------------------------------------------------------------- physics

    def _physics(self, dt: float, burst: int = 1, lag: float = 0.0) -> None:
        """One fixed step: the mode's command, the plant with ground contact, the detectors."""
        with self.lock:
            modes, plant = self.modes, self.plant
            omega, thrust_n = modes.command(self.setpoint, time.monotonic())
            max_n = plant.mass * plant.gravity / self.model.hover_thrust  # thrust 1.0
            thrust_n = float(np.clip(thrust_n, 0.0, max_n))
            self.thrust_n = thrust_n
            on_ground, contact = step_plant(plant, modes.on_ground, omega, thrust_n, dt)
            modes.on_ground = on_ground
            self.sim_time += dt
            if contact.liftoff:
                self.event("liftoff")
            if contact.touchdown_speed is not None:
                self._touchdown(contact.touchdown_speed)
            self._detect(dt)
            if self._tracing:
                self._record(dt, burst, lag)

    def _touchdown(self, speed: float) -> None:
        if speed <= HARD_CONTACT_SPEED:
            self.event(f"touchdown at {speed:.1f} m/s")
            return
        self.event(f"hard ground contact at {speed:.1f} m/s", mavlink.MAV_SEVERITY_ERROR)
        if self.armed:
            # PX4 would have terminated already (failure detector); a crash stops the motors.
            self.modes.set_armed(False, "crash: hard ground contact", mavlink.MAV_SEVERITY_ERROR)

    def _detect(self, dt: float) -> None:
        modes, values = self.modes, self.params.values
        if not modes.armed:
            self.land_detector.reset()
            self.failure_detector.reset()
            return
        if modes.on_ground:
            self.failure_detector.reset()
        elif failure := self.failure_detector.update(self.plant.R, dt, values):
            modes.set_armed(False, f"failure detector: {failure}", mavlink.MAV_SEVERITY_CRITICAL)
            return
        if self.land_detector.update(modes.on_ground, dt, float(values["COM_DISARM_LAND"])):
            modes.set_armed(False, "landed")
            modes.set_mode("HOLD", "landed")

    def _record(self, dt: float, burst: int, lag: float) -> None:
        m = self.modes
        row = trace_row(self.sim_time, dt, burst, lag, self.setpoint, self.plant, m.mode, m.armed)
        self._trace.append((*row, m.on_ground))

    # ---------------------------------------------------------------- link helpers

    def on_armed(self) -> None:
        """Arming (re)starts the detectors and moves home to where the vehicle stands."""
        self.land_detector.reset()
        self.failure_detector.reset()
        self.encoder.home_enu = self.modes.home_enu

    def accept_setpoint(self, sp: Setpoint, content: tuple) -> None:
        self.setpoint = sp
        self.setpoint_times.append(sp.received)
        if content != self._last_setpoint_content:
            self._last_setpoint_content = content
            self.new_setpoint_times.append(sp.received)

    def send_heartbeat(self) -> None:
        if self.link.is_open and self._thread is not None:
            self.encoder.heartbeat(self.mode, self.armed)

    def send_fast_telemetry(self) -> None:
        if self.mute_telemetry:
            return
        with self.lock:
            s = ned_state(self.plant, self.thrust_n, self.on_ground)
        self.encoder.fast(s)

    def send_slow_telemetry(self) -> None:
        with self.lock:
            s = ned_state(self.plant, self.thrust_n, self.on_ground)
            landed = landed_state(self.on_ground, self.mode)
        self.encoder.slow(s, landed)


__all__ = ["PX4_MODES", "SIM_LABEL", "SimVehicle", "parse_endpoint"]
