"""The bridge's asyncio I/O loop: MAVSDK telemetry in, solves out to a worker thread, the
state machine's decisions (service.bridge.machine) sent as offboard setpoints or PX4 modes.

Everything that decides lives in the machine; this module only feeds it and carries out what it
says, so the policy is tested without MAVSDK and this file holds no safety rule of its own.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import pydantic

from schemas.messages import Plan, SolveRequest, Status
from schemas.problem import Problem
from service.bridge.clock import ClockOrigin, PlanClock, tick_rate
from service.bridge.commands import destroy, failsafe_mode, takeoff, until_stopped, wait_telemetry
from service.bridge.guard import LoopGuard
from service.bridge.machine import (
    Failsafe,
    Machine,
    Observation,
    Policy,
    Step,
)
from service.bridge.records import Telemetry, setpoint_message, status_message, tick_record
from service.bridge.setpoint import (
    AttitudeSetpoint,
    NedSetpoint,
    RateSetpoint,
    VelocityBodySetpoint,
    edge_from_problem,
    telemetry_state,
)
from service.bridge.subscribe import subscribe
from service.bridge.worker import Prepare, SolveWorker
from service.frames import ned_to_enu, quat_to_yaw_ned, state_from_ned

log = logging.getLogger("graphmpc.bridge")

Publish = Callable[[str, pydantic.BaseModel], None]
COMMAND_TIMEOUT_S = 5.0


class Bridge:
    """One vehicle's bridge; `run()` is the body of its thread."""

    def __init__(
        self,
        solve: Callable[[SolveRequest], Any],
        problem: Problem | Callable[[], Problem],
        instance: str,
        url: str,
        *,
        offboard: bool,
        policy: Policy,
        rate_hz: float,
        publish: Publish | None,
        takeoff_altitude: float | None,
        connect_timeout_s: float,
        hover_thrust: float | None,
        publish_plans: bool = True,
        prepare: Prepare | None = None,
        clock_origin: ClockOrigin | None = None,
    ) -> None:
        # A callable problem is re-read every tick, so a swap's new bounds and constants apply.
        self._problem_of = problem if callable(problem) else (lambda: problem)
        self.problem = self._problem_of()
        self.hover_thrust = hover_thrust
        self.machine = Machine(policy, edge_from_problem(self.problem, hover_thrust))
        self.stats = self.machine.stats
        self.solve, self.instance, self.url = solve, instance, url
        self.prepare = prepare  # the solve's preparation phase, run by the worker between ticks
        self.offboard, self.rate_hz = offboard, rate_hz
        self._publish, self.publish_plans = publish, publish_plans
        self.takeoff_altitude, self.connect_timeout_s = takeoff_altitude, connect_timeout_s
        self.tel = Telemetry()
        self.status = Status(instance=instance, t=0.0, state="starting")
        # The last body rate may stand for as long as playback would fly it, plus the tick that
        # replaces it (never less than two periods: a tick may wait a period on its solve).
        period = 1.0 / rate_hz
        self.guard = LoopGuard(max(policy.plan_max_age_s, 2 * period) + period, policy.failsafe)
        # the plan clock's grid, started with offboard (on a fleet's shared time 0, if given)
        self.clock = PlanClock(rate_hz, origin=clock_origin)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._stop_requested = threading.Event()
        self._stop_policy: str | None = None
        self._last_sent = time.monotonic()
        self._tick_times: collections.deque[float] = collections.deque(maxlen=50)
        self._status_published = 0.0
        self._system: Any = None
        self._offboard_plugin: Any = None
        self._action: Any = None
        self._was_offboard = False
        self._looping = False
        self._flown_id = ""  # catalogue_id of the plan adopted last: what plan/playback fly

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

    def _set_status(self, state: str, reason: str = "", force: bool = False, **kw: Any) -> None:
        now = time.monotonic()
        if self.machine.latched is not None and state not in ("failsafe", "stopped"):
            # A tick that was under way when a watchdog latched must not paint over it.
            state, reason = "failsafe", self.machine.reason
        changed = state != self.status.state or reason != self.status.reason
        self.status = status_message(
            self.status,
            self.stats,
            t=self.clock.elapsed(now),
            state=state,
            failsafe=self.machine.latched,
            reason=reason,
            tick_hz=tick_rate(self._tick_times),
            **kw,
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

    def _yaw_deg(self) -> float:
        return math.degrees(quat_to_yaw_ned(self.tel.q)) if self.tel.q else 0.0

    # ---------------------------------------------------------------------------- main

    def run(self) -> None:
        self._loop = loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self._main())
        except Exception:
            log.exception("bridge: crashed")
            self._set_status("stopped", "bridge crashed", force=True)
        finally:
            self.guard.close()
            loop.close()

    async def _main(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        self._stop_event = asyncio.Event()
        if self._stop_requested.is_set():
            self._stop_event.set()
        self._set_status("starting", f"connecting {self.url}", force=True)
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        mav = Mavsdk(cfg)
        worker = SolveWorker(self.solve, self.prepare)
        tasks: list[asyncio.Future] = []
        try:
            await mav.add_any_connection(self.url)
            first = mav.first_autopilot(timeout_s=self.connect_timeout_s)
            system = await until_stopped(first, self._stop_event)
            if system is None:
                if not self._stop_event.is_set():
                    self._set_status("stopped", f"no autopilot on {self.url}", force=True)
                    log.error("bridge: no autopilot on %s", self.url)
                return
            self._system = system
            plugins, tasks = subscribe(system, self.tel, self.rate_hz, self._call)
            self._action, self._offboard_plugin = plugins
            tasks.append(asyncio.ensure_future(self._watchdog()))
            await self._fly(worker)
        finally:
            self.guard.stand_down()
            if self._system is not None:
                cmd = self.machine.stop(self._stop_policy)
                if cmd is not None:
                    await self._failsafe(cmd)
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            worker.close()
            self._set_status("stopped", self.status.reason or "stopped", force=True)
            await destroy(mav, COMMAND_TIMEOUT_S)

    async def _takeoff(self) -> None:
        alt = float(self.takeoff_altitude or 0.0)
        if self.tel.position is not None and -self.tel.position[2] > alt - 0.3:
            return  # already up there
        log.info("bridge: takeoff to %.1f m", alt)
        self._set_status("starting", f"takeoff to {alt:.1f} m", force=True)
        assert self._stop_event is not None
        await takeoff(self._action, self.tel, alt, self._stop_event, self._call)

    async def _fly(self, worker: SolveWorker) -> None:
        from mavsdk.asyncio.plugins.offboard import AttitudeRate

        assert self._stop_event is not None
        fresh = self.machine.policy.telemetry_timeout_s
        if not await wait_telemetry(self.tel, fresh, 10.0, self._stop_event):
            if not self._stop_event.is_set():
                cmd = self.machine.stalled("no telemetry within 10 s of connecting")
                if cmd is not None:
                    await self._failsafe(cmd)
            return
        if self.offboard and self.takeoff_altitude is not None:
            await self._takeoff()
        # PX4 needs a setpoint streaming before it accepts offboard: a neutral one.
        if self.machine.edge.ground:
            from mavsdk.asyncio.plugins.offboard import VelocityBodyYawspeed

            stand = VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0)
            await self._call("set_velocity_body", self._offboard_plugin.set_velocity_body(stand))
        else:
            await self._call(
                "set_attitude_rate",
                self._offboard_plugin.set_attitude_rate(AttitudeRate(0, 0, 0, 0)),
            )
        if self.offboard and not self._stop_event.is_set():
            # The first plan control replaces the neutral setpoint before the switch.
            await self._tick(worker)
            if not self.tel.armed:
                await self._call("arm", self._action.arm())
            ok = await self._call("offboard.start", self._offboard_plugin.start())
            if not ok:
                cmd = self.machine.stalled("offboard.start was rejected")
                if cmd is not None:
                    await self._failsafe(cmd)
                return
            self.clock.start(time.monotonic())
            log.info("bridge: offboard started, flying %s at %.1f Hz", self.instance, self.rate_hz)
        self._start_guard()
        period = 1.0 / self.rate_hz
        next_tick = time.monotonic()
        # Takeoff, arming and offboard.start() wait on acks without ticking; they have their
        # own timeouts. From here on the watchdog (in the loop) and the guard (outside) watch.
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
            # On the plan clock, tick k runs at t0 + k / rate: its solve's t is the grid's.
            next_tick = self.clock.next_tick(time.monotonic()) or next_tick + period
            if self.clock.t0 is None and time.monotonic() - next_tick > period:
                next_tick = time.monotonic() + period  # fell behind: skip, do not burst
            if self.machine.latched is not None:
                self._set_status("failsafe", self.status.reason)
                continue
            await self._tick(worker)

    def _start_guard(self) -> None:
        edge = self.machine.edge
        self.guard.start_mavsdk(self._system, lambda: edge.level(self._yaw_deg(), "failsafe"))

    # ---------------------------------------------------------------------------- tick

    def _mode_state(self) -> str:
        if self.tel.mode == "OFFBOARD":
            if self.clock.t0 is None:
                self.clock.start(time.monotonic())  # the pilot switched: the clock starts now
            self._was_offboard = True
            return "offboard"
        return "streaming"

    def _retune(self) -> None:
        problem = self._problem_of()
        if problem is not self.problem:
            self.problem = problem
            self.machine.retune(
                dataclasses.replace(self.machine.policy, dt=problem.horizon.dt),
                edge_from_problem(problem, self.hover_thrust),
            )

    async def _tick(self, worker: SolveWorker) -> None:
        now = time.monotonic()
        self._tick_times.append(now)
        self._retune()
        if self.guard.tripped is not None:
            cmd = self.machine.stalled(self.guard.tripped)
            if cmd is not None:
                await self._failsafe(cmd)
                return
        age = self.tel.age(now)
        mode_state = self._mode_state()
        state = p = None
        if age <= self.machine.policy.telemetry_timeout_s:
            state, p = self._state()
        obs = Observation(now, age, p, self._yaw_deg(), mode_state == "offboard")
        # The state is measured about now, at grid time t; the plan is indexed from there.
        t, at = self.clock.tick(now)
        outcome = None
        if state is not None:
            outcome = await worker.within(SolveRequest(state=state, t=t), 1.0 / self.rate_hz, at)
        self.stats.prepares, self.stats.prepare_ms = worker.prepares, worker.prepare_ms
        step = self.machine.tick(obs, outcome)
        await self._carry_out(step, now, state, mode_state, t)
        if state is not None:  # the next grid tick's solve, after this one's setpoint is out
            worker.prepare(self.clock.next_t(t, self.problem.horizon.dt))

    def _state(self) -> tuple[dict[str, list[float]], list[float]]:
        """The solver's state from the telemetry, and the position (ENU) in it."""
        tel = self.tel
        if telemetry_state(self.problem) == "planar_pose":
            # One SE2 pose: the position on the ground and the heading (ENU, from east).
            p = ned_to_enu(tel.position)  # type: ignore[arg-type]
            yaw = math.pi / 2 - quat_to_yaw_ned(tel.q)  # type: ignore[arg-type]
            yaw = math.atan2(math.sin(yaw), math.cos(yaw))
            return {next(iter(self.problem.state)): [p[0], p[1], yaw]}, p
        if telemetry_state(self.problem) == "point":
            pos = self.problem.position
            assert pos is not None
            p = ned_to_enu(tel.position)  # type: ignore[arg-type]
            state = {pos: p}
            vel = self.problem.velocity_component(pos)
            if vel is not None:
                state[vel] = ned_to_enu(tel.velocity)  # type: ignore[arg-type]
            return state, p
        state = state_from_ned(tel.position, tel.velocity, tel.q)  # type: ignore[arg-type]
        return state, state["p"]

    async def _carry_out(self, step: Step, now: float, state: Any, mode: str, t: float) -> None:
        cmd = step.command
        if isinstance(cmd, Failsafe):
            await self._failsafe(cmd)
            return
        if cmd is None or self.machine.latched is not None:
            return  # latched (a watchdog fired while we solved): the failsafe owns the stream
        if step.adopted is not None:
            self._flown_id = step.adopted.catalogue_id
        await self._send(cmd, self.clock.elapsed(now))
        sol = step.adopted
        if sol is None:
            log.warning("bridge: %s; sent %s", step.reason, cmd.source)
            state_name = self.status.state if self.status.state != "starting" else "streaming"
            self._set_status(state_name, step.reason)
            return
        assert state is not None
        pos = self.problem.position or "p"
        rec = tick_record(t, now, self._position_of(state), sol, pos, self.problem.position_dim)
        self.stats.history.append(rec)
        reason = "" if mode == "offboard" else f"vehicle in {self.tel.mode}"
        if self._was_offboard and mode != "offboard":
            reason = f"vehicle left offboard ({self.tel.mode})"
        self._set_status(
            mode,
            reason,
            solve_ms=sol.solve_ms,
            tracking_error_m=rec.tracking_error_m,
            clearance_m=rec.clearance_m,
        )
        if self.publish_plans and self._publish is not None:
            # The plan being flown, for the dashboard (as the service publishes its solves).
            data = dict(sol)
            data.update(instance=self.instance, seq=self.stats.solves_ok)
            self._put("plan", Plan.model_construct(**data))

    def _position_of(self, state: dict[str, list[float]]) -> list[float]:
        if telemetry_state(self.problem) == "planar_pose":
            return list(next(iter(state.values()))[:2]) + [0.0]
        return state[self.problem.position or "p"]

    async def _send(
        self, sp: RateSetpoint | AttitudeSetpoint | VelocityBodySetpoint | NedSetpoint, t: float
    ) -> bool:
        from mavsdk.asyncio.plugins.offboard import (
            Attitude,
            AttitudeRate,
            PositionNedYaw,
            VelocityBodyYawspeed,
            VelocityNedYaw,
        )

        if isinstance(sp, NedSetpoint):
            if self.guard.tripped is not None:
                return False  # the guard leveled the vehicle: never overwrite that with a plan
            if sp.kind == "velocity":
                v = VelocityNedYaw(sp.north, sp.east, sp.down, sp.yaw_deg)
                coro = self._offboard_plugin.set_velocity_ned(v)
            else:
                pos = PositionNedYaw(sp.north, sp.east, sp.down, sp.yaw_deg)
                coro = self._offboard_plugin.set_position_ned(pos)
            ok = await self._call(f"set_{sp.kind}_ned ({sp.source})", coro)
        elif isinstance(sp, VelocityBodySetpoint):
            if self.guard.tripped is not None and sp.source in ("plan", "playback"):
                return False  # the guard stopped the vehicle: never overwrite that with a plan
            v = VelocityBodyYawspeed(sp.forward, sp.right, sp.down, sp.yawspeed_deg)
            ok = await self._call(
                f"set_velocity_body ({sp.source})", self._offboard_plugin.set_velocity_body(v)
            )
        elif isinstance(sp, RateSetpoint):
            if self.guard.tripped is not None:
                return False  # the guard leveled the vehicle: never overwrite that with a rate
            coro = self._offboard_plugin.set_attitude_rate(AttitudeRate(*sp.rates_deg, sp.thrust))
            ok = await self._call("set_attitude_rate", coro)
        else:
            att = Attitude(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust)
            ok = await self._call(
                f"set_attitude ({sp.source})", self._offboard_plugin.set_attitude(att)
            )
        if not ok:
            return False
        self._last_sent = time.monotonic()
        moving = sp.source in ("plan", "playback")
        kind = "rates" if isinstance(sp, RateSetpoint) else "attitude"
        if isinstance(sp, NedSetpoint):
            kind = "velocity"  # a plan's: the guard levels the vehicle if it stands too long
        if isinstance(sp, VelocityBodySetpoint):
            kind = "velocity" if moving else "attitude"  # a stop is the safe setpoint
        self.guard.sent(kind)
        self.stats.setpoints_sent += 1
        message = setpoint_message(sp, t, self._flown_id)
        if message is not None:
            self._put("setpoint", message)
        return True

    # ------------------------------------------------------------------------ failsafe

    async def _watchdog(self) -> None:
        """Independent of the tick: stale telemetry or no setpoint sent for K periods."""
        assert self._stop_event is not None
        while not self._stop_event.is_set():
            await asyncio.sleep(0.02)
            if self.machine.latched is not None or not self._looping:
                continue
            now = time.monotonic()
            if self.guard.tripped is not None:  # the loop was stalled: say so, first
                cmd = self.machine.stalled(self.guard.tripped)
            else:
                cmd = self.machine.watch(now, self.tel.age(now), now - self._last_sent)
            if cmd is not None:
                await self._failsafe(cmd)

    async def _failsafe(self, cmd: Failsafe) -> None:
        """Carry out a latched failsafe: level hover setpoint first, then the PX4 mode."""
        policy, reason = cmd.policy, cmd.reason
        self.guard.stand_down()
        # A planned stop is not an alarm; everything else is.
        level = logging.INFO if reason == "bridge stopping" else logging.WARNING
        log.log(level, "bridge: FAILSAFE %s: %s", policy, reason)
        self._set_status("failsafe", reason, force=True)
        if self._offboard_plugin is None:
            return
        # First stop repeating the plan: a level attitude at hover thrust, current heading.
        await self._send(
            self.machine.edge.level(self._yaw_deg(), "failsafe"),
            self.clock.elapsed(time.monotonic()),
        )
        await failsafe_mode(policy, self.tel, self._offboard_plugin, self._action, self._call)
        log.log(level, "bridge: failsafe %s commanded", policy)
