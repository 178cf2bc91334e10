"""MAVSDK bridge: PX4 telemetry -> solver state, first control -> offboard attitude-rate setpoint.

This is the only place where PX4's frames meet the solver's: telemetry arrives NED/FRD and is
converted to ENU/FLU (service.frames); the control goes back as FRD body rates in deg/s with the
thrust normalised 0..1 through the model's hover thrust.

Safety: MAVSDK re-sends the last setpoint at 20 Hz for as long as it lives, so PX4's own
offboard-loss failsafe never fires while this process runs. The bridge therefore watches itself:
telemetry older than `telemetry_timeout_s`, `max_failures` failed or late solves in a row, or
the bridge/service stopping trigger the configured failsafe. A `constraint_violation` plan (a soft
constraint bent beyond `solver.violation_tolerance`) is still the solver's best control: the
bridge flies it like an ok one and counts it in `Status.constraint_violations`; it does not
count towards the failsafe:

    hover  a level-attitude, hover-thrust offboard setpoint (the vehicle's attitude loop flies it)
    hold   PX4 Hold (AUTO.LOITER): the vehicle's position controller holds where it is
    land   PX4 Land

Every failsafe first replaces the streamed setpoint with the level hover one, so even if the
mode command does not get through, MAVSDK is no longer repeating a stale plan. A failsafe is
latched: the bridge never resumes a plan by itself. Stopping the bridge escalates `hover` to
`hold`, since nothing would keep streaming the hover setpoint afterwards.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pydantic

from schemas.messages import USABLE_STATUSES, Plan, Setpoint, Solution, SolveRequest, Status
from schemas.problem import Problem, QuadrotorModel, UniversalModel
from service.frames import flu_to_frd, quat_to_yaw_ned, state_from_ned

log = logging.getLogger("graphmpc.bridge")

Publish = Callable[[str, pydantic.BaseModel], None]
FAILSAFES = ("hover", "hold", "land")
COMMAND_TIMEOUT_S = 5.0


@dataclass
class Telemetry:
    """Latest PX4 telemetry (NED/FRD as received) with its monotonic receive times."""

    position: list[float] | None = None
    velocity: list[float] | None = None
    q: list[float] | None = None
    rates: list[float] | None = None
    t_posvel: float = 0.0
    t_q: float = 0.0
    t_rates: float = 0.0
    mode: str = "UNKNOWN"
    armed: bool = False

    def age(self, now: float) -> float:
        """Age of the oldest of the streams the state needs (inf before the first sample)."""
        if self.position is None or self.q is None or self.rates is None:
            return math.inf
        return now - min(self.t_posvel, self.t_q, self.t_rates)


@dataclass
class TickRecord:
    """One control tick, kept for status lines and tests."""

    t: float  # s on the bridge's plan clock
    wall: float  # monotonic s
    p: list[float]  # measured position, ENU
    ref_p: list[float] | None
    tracking_error_m: float | None
    clearance_m: float | None
    solve_ms: float
    status: str


@dataclass
class BridgeStats:
    ticks: int = 0
    solves_ok: int = 0
    failures: int = 0  # failed or late solves, total
    constraint_violations: int = 0  # flown plans whose status was constraint_violation
    setpoints_sent: int = 0
    history: collections.deque[TickRecord] = field(
        default_factory=lambda: collections.deque(maxlen=20000)
    )


class _SolveWorker:
    """One daemon thread running solves, so a hung solver can neither block the event loop
    nor keep the process alive at exit."""

    def __init__(self, solve: Callable[[SolveRequest], Solution]):
        self._solve = solve
        self._queue: collections.deque[tuple[SolveRequest, concurrent.futures.Future]] = (
            collections.deque()
        )
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="graphmpc-bridge-solve", daemon=True)
        self._thread.start()

    def submit(self, request: SolveRequest) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._cv:
            self._queue.append((request, fut))
            self._cv.notify()
        return fut

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                request, fut = self._queue.popleft()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(self._solve(request))
            except BaseException as e:  # noqa: BLE001 - reported as a failed solve
                fut.set_exception(e)


_mavsdk_logs_routed = False


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines (coloured, on stderr by default) to the `mavsdk` logger, so
    they obey the application's log level instead of cluttering the status line."""
    global _mavsdk_logs_routed
    if _mavsdk_logs_routed:
        return
    import atexit

    from mavsdk.logging import LogLevel, log_subscribe, log_unsubscribe

    mlog = logging.getLogger("mavsdk")
    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.DEBUG,  # "New system on ..." is noise to an operator
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def handler(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        mlog.log(levels.get(level, logging.INFO), "%s", message)
        return True  # handled: MAVSDK prints nothing itself

    log_subscribe(handler)
    # C threads must not call back into an interpreter that is shutting down.
    atexit.register(log_unsubscribe)
    _mavsdk_logs_routed = True


def thrust_to_normalised(thrust_n: float, mass: float, gravity: float, hover: float) -> float:
    """PX4's 0..1 thrust for a thrust in newtons, through the hover thrust (clipped)."""
    if not math.isfinite(thrust_n):
        raise ValueError("thrust is not finite")
    return float(min(1.0, max(0.0, thrust_n / (mass * gravity) * hover)))


def attitude_rate_setpoint(
    u: dict[str, list[float]], mass: float, gravity: float, hover: float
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


class BridgeHandle:
    """What start_bridge returns: the running bridge. stop() runs the failsafe, then closes."""

    def __init__(self, bridge: _Bridge, thread: threading.Thread):
        self._bridge = bridge
        self._thread = thread

    @property
    def status(self) -> Status:
        """The latest Status (also published on graphmpc/@v1/<instance>/status)."""
        return self._bridge.status

    @property
    def stats(self) -> BridgeStats:
        return self._bridge.stats

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def wait_for(self, pred: Callable[[Status], bool], timeout: float) -> bool:
        """Poll the status until pred holds (True) or the timeout passes (False)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred(self.status):
                return True
            if not self._thread.is_alive():
                break
            time.sleep(0.02)
        return pred(self.status)

    def stop(self, timeout: float = 15.0, failsafe: str | None = None) -> None:
        """Command the failsafe (or `failsafe`, e.g. "land" when a demo ends; hover escalates
        to hold), publish 'stopped', close MAVSDK."""
        if failsafe is not None and failsafe not in FAILSAFES:
            raise ValueError(f"failsafe must be one of {FAILSAFES}, got {failsafe!r}")
        self._bridge.request_stop(failsafe)
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("bridge: did not stop within %.0f s", timeout)


def px4_refusal(problem: Problem) -> str | None:
    """Why the bridge cannot fly `problem`, or None: PX4's offboard setpoints are body rates and
    collective thrust, which only the multirotor presets' controls map onto."""
    model = problem.model
    if isinstance(model, QuadrotorModel | UniversalModel):
        return None
    return (
        f"the MAVSDK bridge maps body rates and thrust to PX4 offboard setpoints, which only the "
        f"quadrotor and universal presets have; model {model.type!r} "
        f"(controls {', '.join(problem.controls)}) cannot be flown through PX4"
    )


class _Bridge:
    def __init__(
        self,
        solve: Callable[[SolveRequest], Solution],
        problem: Problem,
        instance: str,
        url: str,
        *,
        offboard: bool,
        rate_hz: float | None,
        failsafe: str,
        publish: Publish | None,
        telemetry_timeout_s: float,
        max_failures: int,
        takeoff_altitude: float | None,
        connect_timeout_s: float,
        hover_thrust: float | None,
        publish_plans: bool = True,
    ) -> None:
        model = problem.model
        refusal = px4_refusal(problem)
        if refusal is not None:
            raise ValueError(refusal)
        if failsafe not in FAILSAFES:
            raise ValueError(f"failsafe must be one of {FAILSAFES}, got {failsafe!r}")
        if max_failures < 1 or telemetry_timeout_s <= 0:
            raise ValueError("max_failures must be >= 1 and telemetry_timeout_s > 0")
        self.solve = solve
        self.problem = problem
        self.instance = instance
        self.url = url
        self.offboard = offboard
        self.rate_hz = float(rate_hz or problem.rate_hz())
        if not 0 < self.rate_hz <= 1000:
            raise ValueError(f"rate must be in (0, 1000] Hz, got {self.rate_hz}")
        self.failsafe_policy = failsafe
        self._publish = publish
        self.telemetry_timeout_s = telemetry_timeout_s
        self.max_failures = max_failures
        self.takeoff_altitude = takeoff_altitude
        self.connect_timeout_s = connect_timeout_s
        self.mass = model.mass
        self.gravity = model.gravity
        self.hover = hover_thrust or getattr(model, "hover_thrust", None) or 0.5
        self.dt = problem.horizon.dt
        self.tel = Telemetry()
        self.stats = BridgeStats()
        self.status = Status(instance=instance, t=0.0, state="starting")
        self._t0: float | None = None  # monotonic time the plan clock started (offboard)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._stop_requested = threading.Event()
        self._latched: str | None = None  # failsafe taken, if any
        self._bad_in_row = 0
        self._last_sent = time.monotonic()
        self._last_solution: Solution | None = None
        self._last_solution_wall = 0.0
        self._tick_times: collections.deque[float] = collections.deque(maxlen=50)
        self._status_published = 0.0
        self._system: Any = None
        self._offboard_plugin: Any = None
        self._action: Any = None
        self._was_offboard = False
        self._pending: concurrent.futures.Future | None = None
        self._stop_policy: str | None = None
        self._looping = False
        self.publish_plans = publish_plans

    # ------------------------------------------------------------------------- plumbing

    def request_stop(self, policy: str | None = None) -> None:
        self._stop_policy = policy
        self._stop_requested.set()
        loop, ev = self._loop, self._stop_event
        if loop is not None and ev is not None:
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:
                pass  # loop already closed

    def _put(self, suffix: str, msg: pydantic.BaseModel) -> None:
        if self._publish is None:
            return
        try:
            self._publish(suffix, msg)
        except Exception:  # noqa: BLE001 - a dashboard hiccup must not stop the flight
            log.exception("bridge: publish %s failed", suffix)

    def _plan_t(self, now: float) -> float:
        return 0.0 if self._t0 is None else now - self._t0

    def _set_status(self, state: str, reason: str = "", force: bool = False, **kw: Any) -> None:
        now = time.monotonic()
        changed = state != self.status.state or reason != self.status.reason
        ticks = list(self._tick_times)
        tick_hz = (len(ticks) - 1) / (ticks[-1] - ticks[0]) if len(ticks) > 2 else 0.0
        self.status = Status(
            instance=self.instance,
            t=self._plan_t(now),
            state=state,  # type: ignore[arg-type]
            failsafe=self._latched,  # type: ignore[arg-type]
            reason=reason,
            tick_hz=tick_hz,
            solve_ms=kw.get("solve_ms", self.status.solve_ms),
            tracking_error_m=kw.get("tracking_error_m", self.status.tracking_error_m),
            clearance_m=kw.get("clearance_m", self.status.clearance_m),
            constraint_violations=self.stats.constraint_violations,
        )
        if changed or force or now - self._status_published >= 0.2:
            self._status_published = now
            self._put("status", self.status)

    async def _call(self, what: str, coro: Any) -> bool:
        try:
            await asyncio.wait_for(coro, COMMAND_TIMEOUT_S)
            return True
        except Exception as e:  # noqa: BLE001 - MAVSDK raises its own error types
            log.warning("bridge: %s failed: %s", what, e)
            return False

    # ---------------------------------------------------------------------------- main

    def run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        except Exception:
            log.exception("bridge: crashed")
            self._set_status("stopped", "bridge crashed", force=True)
        finally:
            loop.close()

    async def _main(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        self._stop_event = asyncio.Event()
        if self._stop_requested.is_set():
            self._stop_event.set()
        self._set_status("starting", f"connecting {self.url}", force=True)
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        mav = Mavsdk(cfg)
        worker = _SolveWorker(self.solve)
        tasks: list[asyncio.Task] = []
        try:
            await mav.add_any_connection(self.url)
            system = await self._until_stopped(
                mav.first_autopilot(timeout_s=self.connect_timeout_s)
            )
            if system is None:
                if not self._stop_event.is_set():
                    self._set_status("stopped", f"no autopilot on {self.url}", force=True)
                    log.error("bridge: no autopilot on %s", self.url)
                return
            self._system = system
            tasks = self._subscribe(system)
            await self._fly(worker)
        finally:
            if self._system is not None:
                policy = self._stop_policy or self.failsafe_policy
                policy = "hold" if policy == "hover" else policy
                # Never downgrade a landing to a hold.
                if self._latched != policy and self._latched != "land":
                    await self._failsafe("bridge stopping", policy=policy, force=True)
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            worker.close()
            last = self.status
            self._latched = last.failsafe
            self._set_status("stopped", last.reason or "stopped", force=True)
            mav.destroy()

    async def _until_stopped(self, coro: Any) -> Any:
        """Await coro unless stop is requested first (then None)."""
        assert self._stop_event is not None
        task = asyncio.ensure_future(coro)
        stopper = asyncio.ensure_future(self._stop_event.wait())
        done, _ = await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        stopper.cancel()
        if task in done:
            return task.result()
        task.cancel()
        return None

    def _subscribe(self, system: Any) -> list[asyncio.Task]:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        tel = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._offboard_plugin = OffboardAsync(system)
        self._telemetry_plugin = tel
        t = self.tel

        async def posvel() -> None:
            async for pv in tel.subscribe_position_velocity_ned():
                p, v = pv.position, pv.velocity
                t.position = [p.north_m, p.east_m, p.down_m]
                t.velocity = [v.north_m_s, v.east_m_s, v.down_m_s]
                t.t_posvel = time.monotonic()

        async def attitude() -> None:
            async for q in tel.subscribe_attitude_quaternion():
                t.q = [q.w, q.x, q.y, q.z]
                t.t_q = time.monotonic()

        async def rates() -> None:
            async for w in tel.subscribe_attitude_angular_velocity_body():
                t.rates = [w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s]
                t.t_rates = time.monotonic()

        async def mode() -> None:
            async for m in tel.subscribe_flight_mode():
                t.mode = m.name

        async def armed() -> None:
            async for a in tel.subscribe_armed():
                t.armed = bool(a)

        async def rates_up() -> None:
            # PX4 streams these slower on some links; ask for enough (best effort).
            hz = max(50.0, 2 * self.rate_hz)
            for name in ("position_velocity_ned", "attitude_quaternion"):
                await self._call(f"set_rate_{name}", getattr(tel, f"set_rate_{name}")(hz))

        return [
            asyncio.ensure_future(c())
            for c in (posvel, attitude, rates, mode, armed, self._watchdog, rates_up)
        ]

    async def _wait_telemetry(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        assert self._stop_event is not None
        while time.monotonic() < end and not self._stop_event.is_set():
            if self.tel.age(time.monotonic()) < self.telemetry_timeout_s:
                return True
            await asyncio.sleep(0.02)
        return False

    async def _takeoff(self) -> None:
        """PX4 takeoff to the given altitude before offboard (the vehicle flies it itself)."""
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        alt = float(self.takeoff_altitude or 0.0)
        if self.tel.position is not None and -self.tel.position[2] > alt - 0.3:
            return  # already up there
        log.info("bridge: takeoff to %.1f m", alt)
        self._set_status("starting", f"takeoff to {alt:.1f} m", force=True)
        await self._call("set_takeoff_altitude", self._action.set_takeoff_altitude(alt))
        await self._call("arm", self._action.arm())
        await self._call("takeoff", self._action.takeoff())
        assert self._stop_event is not None
        end = time.monotonic() + 30.0
        seen_takeoff = False
        while time.monotonic() < end and not self._stop_event.is_set():
            seen_takeoff |= self.tel.mode == FlightMode.TAKEOFF.name
            up = self.tel.position is not None and -self.tel.position[2] > alt - 0.15
            if up and (seen_takeoff and self.tel.mode != FlightMode.TAKEOFF.name):
                return
            await asyncio.sleep(0.05)
        log.warning("bridge: takeoff did not finish in 30 s; continuing")

    async def _fly(self, worker: _SolveWorker) -> None:
        from mavsdk.asyncio.plugins.offboard import AttitudeRate

        assert self._stop_event is not None
        if not await self._wait_telemetry(10.0):
            if not self._stop_event.is_set():
                await self._failsafe("no telemetry within 10 s of connecting")
            return
        if self.offboard and self.takeoff_altitude is not None:
            await self._takeoff()
        # PX4 needs a setpoint streaming before it accepts offboard: a neutral one.
        await self._call(
            "set_attitude_rate", self._offboard_plugin.set_attitude_rate(AttitudeRate(0, 0, 0, 0))
        )
        if self.offboard and not self._stop_event.is_set():
            # The first plan control replaces the neutral setpoint before the switch.
            await self._tick(worker)
            if not self.tel.armed:
                await self._call("arm", self._action.arm())
            ok = await self._call("offboard.start", self._offboard_plugin.start())
            if not ok and self._latched is None:
                await self._failsafe("offboard.start was rejected")
                return
            self._t0 = time.monotonic()
            log.info("bridge: offboard started, flying %s at %.1f Hz", self.instance, self.rate_hz)
        period = 1.0 / self.rate_hz
        next_tick = time.monotonic()
        # Takeoff, arming and offboard.start() wait on acks without ticking; they have their
        # own timeouts. From here on the watchdog guards the loop.
        self._last_sent = time.monotonic()
        self._looping = True
        while not self._stop_event.is_set():
            now = time.monotonic()
            if next_tick > now:
                try:
                    await asyncio.wait_for(self._stop_event.wait(), next_tick - now)
                    break
                except TimeoutError:
                    pass
            next_tick += period
            if time.monotonic() - next_tick > period:
                next_tick = time.monotonic() + period  # fell behind: skip, do not burst
            if self._latched is not None:
                self._set_status("failsafe", self.status.reason)
                continue
            await self._tick(worker)

    # ---------------------------------------------------------------------------- tick

    def _mode_state(self) -> str:
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        if self.tel.mode == FlightMode.OFFBOARD.name:
            if self._t0 is None:
                self._t0 = time.monotonic()  # the pilot switched: the plan clock starts now
            self._was_offboard = True
            return "offboard"
        return "streaming"

    async def _tick(self, worker: _SolveWorker) -> None:
        now = time.monotonic()
        self._tick_times.append(now)
        self.stats.ticks += 1
        age = self.tel.age(now)
        if age > self.telemetry_timeout_s:
            await self._failsafe(f"telemetry stale ({age:.2f} s > {self.telemetry_timeout_s} s)")
            return
        state = state_from_ned(self.tel.position, self.tel.velocity, self.tel.q)  # type: ignore[arg-type]
        mode_state = self._mode_state()
        t = self._plan_t(now)
        deadline = 1.0 / self.rate_hz
        pending = self._pending
        if pending is not None and not pending.done():
            # Still busy with a late solve: queueing another behind it would only be later.
            await self._bad(f"solve missed its {deadline * 1000:.0f} ms deadline", now)
            return
        fut = worker.submit(SolveRequest(state=state, t=t))
        self._pending = fut
        try:
            waiter = asyncio.wrap_future(fut)
            # A late solve's exception is dropped with it; mark it retrieved so asyncio is quiet.
            waiter.add_done_callback(lambda f: f.cancelled() or f.exception())
            sol = await asyncio.wait_for(asyncio.shield(waiter), deadline)
        except TimeoutError:
            # Its result, when it comes, is for an old state: it is dropped.
            await self._bad(f"solve missed its {deadline * 1000:.0f} ms deadline", now)
            return
        except Exception as e:  # noqa: BLE001 - any solver exception is a failed solve
            await self._bad(f"solve raised {type(e).__name__}: {e}", now)
            return
        if sol.status not in USABLE_STATUSES:
            await self._bad(f"solve status {sol.status}: {sol.message}".rstrip(": "), now, sol)
            return
        try:
            rate, thrust = self._control(sol.controls[0])
        except (ValueError, KeyError, IndexError) as e:
            await self._bad(f"unusable control: {e}", now, sol)
            return
        if self._latched is not None:
            return  # the watchdog fired while we solved
        self._bad_in_row = 0
        self.stats.solves_ok += 1
        if sol.status == "constraint_violation":
            self.stats.constraint_violations += 1
        self._last_solution, self._last_solution_wall = sol, now
        await self._send(rate, thrust, t, "plan")
        self._record(t, now, state, sol, mode_state)
        if self.publish_plans and self._publish is not None:
            # The plan being flown, for the dashboard (as the service publishes its solves).
            data = dict(sol)
            data.update(instance=self.instance, seq=self.stats.solves_ok)
            self._put("plan", Plan.model_construct(**data))

    def _control(self, u: dict[str, list[float]]) -> tuple[list[float], float]:
        return attitude_rate_setpoint(u, self.mass, self.gravity, self.hover)

    async def _bad(self, reason: str, now: float, sol: Solution | None = None) -> None:
        """A failed or late solve: fly the previous plan's next control, failsafe after K."""
        self._bad_in_row += 1
        self.stats.failures += 1
        log.warning("bridge: %s (%d in a row)", reason, self._bad_in_row)
        if self._bad_in_row >= self.max_failures:
            await self._failsafe(f"{reason}; {self._bad_in_row} in a row")
            return
        prev = self._last_solution
        if prev is not None:
            k = int(round((now - self._last_solution_wall) / self.dt))
            if 0 < k < len(prev.controls):
                try:
                    rate, thrust = self._control(prev.controls[k])
                    await self._send(rate, thrust, self._plan_t(now), "plan")
                except ValueError:
                    pass
        self._set_status(
            self.status.state if self.status.state != "starting" else "streaming", reason
        )

    async def _send(self, rates_deg: list[float], thrust: float, t: float, source: str) -> None:
        from mavsdk.asyncio.plugins.offboard import AttitudeRate

        ok = await self._call(
            "set_attitude_rate",
            self._offboard_plugin.set_attitude_rate(AttitudeRate(*rates_deg, thrust)),
        )
        if not ok:
            return
        self._last_sent = time.monotonic()
        self.stats.setpoints_sent += 1
        self._put(
            "setpoint",
            Setpoint(
                t=t,
                roll_rate_deg_s=rates_deg[0],
                pitch_rate_deg_s=rates_deg[1],
                yaw_rate_deg_s=rates_deg[2],
                thrust=thrust,
                source=source,  # type: ignore[arg-type]
            ),
        )

    def _record(self, t: float, now: float, state: dict, sol: Solution, mode_state: str) -> None:
        p = np.asarray(state["p"], dtype=float)
        ref_p = sol.reference[0].get("p") if sol.reference else None
        err = float(np.linalg.norm(p - np.asarray(ref_p))) if ref_p is not None else None
        clearance = None
        for ob in sol.obstacles:
            c = np.asarray(ob.positions[0], dtype=float)
            d = p - c
            if ob.shape == "cylinder":
                d = d[:2]
            gap = float(np.linalg.norm(d)) - ob.radius
            clearance = gap if clearance is None else min(clearance, gap)
        self.stats.history.append(
            TickRecord(t, now, p.tolist(), ref_p, err, clearance, sol.solve_ms, sol.status)
        )
        reason = "" if mode_state == "offboard" else f"vehicle in {self.tel.mode}"
        if self._was_offboard and mode_state != "offboard":
            reason = f"vehicle left offboard ({self.tel.mode})"
        self._set_status(
            mode_state, reason, solve_ms=sol.solve_ms, tracking_error_m=err, clearance_m=clearance
        )

    # ------------------------------------------------------------------------ failsafe

    async def _watchdog(self) -> None:
        """Independent of the tick: stale telemetry or no setpoint sent for K periods."""
        assert self._stop_event is not None
        limit = max(self.max_failures / self.rate_hz, self.telemetry_timeout_s)
        while not self._stop_event.is_set():
            await asyncio.sleep(0.02)
            if self._latched is not None or not self._looping:
                continue
            now = time.monotonic()
            age = self.tel.age(now)
            if age > self.telemetry_timeout_s:
                await self._failsafe(
                    f"telemetry stale ({age:.2f} s > {self.telemetry_timeout_s} s)"
                )
            elif now - self._last_sent > limit + 1.0 / self.rate_hz:
                await self._failsafe(f"no setpoint sent for {now - self._last_sent:.2f} s")

    async def _failsafe(self, reason: str, policy: str | None = None, force: bool = False) -> None:
        from mavsdk.asyncio.plugins.offboard import Attitude
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        policy = policy or self.failsafe_policy
        if self._latched is not None and not force:
            return
        self._latched = policy
        # A planned stop is not an alarm; everything else is.
        level = logging.INFO if reason == "bridge stopping" else logging.WARNING
        log.log(level, "bridge: FAILSAFE %s: %s", policy, reason)
        self._set_status("failsafe", reason, force=True)
        if self._offboard_plugin is None:
            return
        # First stop repeating the plan: a level attitude at hover thrust, current heading.
        yaw = math.degrees(quat_to_yaw_ned(self.tel.q)) if self.tel.q else 0.0
        await self._call(
            "set_attitude (failsafe hover)",
            self._offboard_plugin.set_attitude(Attitude(0.0, 0.0, yaw, self.hover)),
        )
        self._put(
            "setpoint",
            Setpoint(
                t=self._plan_t(time.monotonic()),
                roll_rate_deg_s=0.0,
                pitch_rate_deg_s=0.0,
                yaw_rate_deg_s=0.0,
                thrust=self.hover,
                source="failsafe",
            ),
        )
        if policy == "hold":
            if self.tel.mode == FlightMode.OFFBOARD.name:
                # offboard.stop() both ends MAVSDK's stream and puts PX4 in Hold.
                if not await self._call("offboard.stop", self._offboard_plugin.stop()):
                    await self._call("action.hold", self._action.hold())
            elif self.tel.mode != FlightMode.HOLD.name:
                await self._call("action.hold", self._action.hold())
        elif policy == "land":
            await self._call("action.land", self._action.land())
        log.log(level, "bridge: failsafe %s commanded", policy)


def start_bridge(
    solve: Callable[[SolveRequest], Solution],
    problem: Problem,
    instance: str,
    url: str,
    *,
    offboard: bool,
    rate_hz: float | None = None,
    failsafe: str = "hold",
    publish: Publish | None = None,
    telemetry_timeout_s: float = 0.3,
    max_failures: int = 3,
    takeoff_altitude: float | None = None,
    connect_timeout_s: float = 30.0,
    hover_thrust: float | None = None,
    publish_plans: bool = True,
) -> BridgeHandle:
    """Connect to the vehicle at `url` (e.g. udpin://0.0.0.0:14540) and fly `solve`'s plans.

    Runs its asyncio loop in a daemon thread and returns at once. offboard=True streams a
    setpoint, arms and starts offboard (after a PX4 takeoff to takeoff_altitude, if given);
    otherwise it streams and the pilot switches to offboard. publish(suffix, msg) receives the
    Status, Setpoint and (publish_plans) Plan messages for graphmpc/@v1/<instance>/<suffix>.
    """
    route_mavsdk_logs()
    bridge = _Bridge(
        solve,
        problem,
        instance,
        url,
        offboard=offboard,
        rate_hz=rate_hz,
        failsafe=failsafe,
        publish=publish,
        telemetry_timeout_s=telemetry_timeout_s,
        max_failures=max_failures,
        takeoff_altitude=takeoff_altitude,
        connect_timeout_s=connect_timeout_s,
        hover_thrust=hover_thrust,
        publish_plans=publish_plans,
    )
    thread = threading.Thread(target=bridge.run, name=f"graphmpc-bridge-{instance}", daemon=True)
    thread.start()
    return BridgeHandle(bridge, thread)
