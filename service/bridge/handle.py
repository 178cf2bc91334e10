"""start_bridge and the handle it returns: the bridge's public face."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from schemas.messages import Solution, SolveRequest, Status
from schemas.problem import Problem
from service.bridge.clock import ClockOrigin
from service.bridge.loop import Bridge, Publish
from service.bridge.machine import FAILSAFES, Policy
from service.bridge.records import BridgeStats
from service.bridge.setpoint import px4_refusal
from service.bridge.worker import Prepare, route_mavsdk_logs

log = logging.getLogger("graphmpc.bridge")


class BridgeHandle:
    """What start_bridge returns: the running bridge. stop() runs the failsafe, then closes."""

    def __init__(self, bridge: Bridge, thread: threading.Thread):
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


def start_bridge(
    solve: Callable[[SolveRequest], Solution],
    problem: Problem | Callable[[], Problem],
    instance: str,
    url: str,
    *,
    offboard: bool,
    rate_hz: float | None = None,
    failsafe: str = "hold",
    publish: Publish | None = None,
    telemetry_timeout_s: float = 0.3,
    max_failures: int = 3,
    plan_max_age_s: float = 0.25,
    divergence_m: float = 1.0,
    takeoff_altitude: float | None = None,
    connect_timeout_s: float = 30.0,
    hover_thrust: float | None = None,
    publish_plans: bool = True,
    prepare: Prepare | None = None,
    clock_origin: ClockOrigin | None = None,
) -> BridgeHandle:
    """Connect to the vehicle at `url` (e.g. udpin://0.0.0.0:14540) and fly `solve`'s plans.

    Runs its asyncio loop in a daemon thread and returns at once. offboard=True streams a
    setpoint, arms and starts offboard (after a PX4 takeoff to takeoff_altitude, if given);
    otherwise it streams and the pilot switches to offboard. publish(suffix, msg) receives the
    Status, Setpoint and (publish_plans) Plan messages for graphmpc/@v1/<instance>/<suffix>.
    `problem` may be a callable returning the problem in force (re-read every tick, so a
    swapped problem's bounds and constants apply). `prepare(t)` (Instance.prepare, beside the
    claimed solve) is called after each solve with the next tick's time, outside the solve's
    timing, when the period is a whole number of the plan's steps (real-time iteration).
    `clock_origin`: plan time 0 shared with other bridges (a fleet: one time base for the
    plans they read of each other), else this bridge's offboard start.
    ValueError names a bad argument.
    """
    first = problem() if callable(problem) else problem
    refusal = px4_refusal(first)
    if refusal is not None:
        raise ValueError(refusal)
    rate = float(rate_hz or first.rate_hz())
    if not 0 < rate <= 1000:
        raise ValueError(f"rate_hz must be in (0, 1000], got {rate}")
    policy = Policy(
        period_s=1.0 / rate,
        dt=first.horizon.dt,
        max_failures=max_failures,
        telemetry_timeout_s=telemetry_timeout_s,
        plan_max_age_s=plan_max_age_s,
        divergence_m=divergence_m,
        failsafe=failsafe,
    )
    route_mavsdk_logs()
    bridge = Bridge(
        solve,
        problem,
        instance,
        url,
        offboard=offboard,
        policy=policy,
        rate_hz=rate,
        publish=publish,
        takeoff_altitude=takeoff_altitude,
        connect_timeout_s=connect_timeout_s,
        hover_thrust=hover_thrust,
        publish_plans=publish_plans,
        prepare=prepare,
        clock_origin=clock_origin,
    )
    thread = threading.Thread(target=bridge.run, name=f"graphmpc-bridge-{instance}", daemon=True)
    thread.start()
    return BridgeHandle(bridge, thread)
