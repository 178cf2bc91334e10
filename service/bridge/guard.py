"""The loop guard: a plain thread that notices when the bridge's asyncio loop stops ticking.

MAVSDK re-sends the last setpoint from its own C++ threads at 20 Hz whatever Python does, so a
stalled event loop (a long GIL-holding call, a blocked callback) would hold the last body rate
for as long as the stall lasts: the one thing the bridge must never do. The guard runs outside
the loop: if the last setpoint sent is a body rate older than `limit_s`, it replaces it at once
with the level hover attitude through MAVSDK's synchronous offboard API, and reports the stall;
the loop latches the failsafe when it runs again. If the loop is still stalled `escalate_s`
later, the guard commands the failsafe policy itself (hold: offboard.stop; land: action.land).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from service.bridge.setpoint import AttitudeSetpoint, VelocityBodySetpoint

log = logging.getLogger("graphmpc.bridge")

POLL_S = 0.02


class LoopGuard:
    """Started with `start(offboard, action, level)`; `sent(kind)` from the loop on every send."""

    def __init__(self, limit_s: float, policy: str, escalate_s: float = 1.0) -> None:
        self.limit_s = limit_s
        self.policy = policy
        self.escalate_s = escalate_s
        self.tripped: str | None = None  # the stall reason, read by the loop
        self._last_sent = time.monotonic()
        self._last_kind = "none"
        self._done = False  # the loop took over (latched) or stopped: the guard stands down
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._offboard = None
        self._action = None
        self._level: Callable[[], object] | None = None

    def sent(self, kind: str) -> None:
        """The loop sent a setpoint of `kind` (rates | velocity | attitude) just now."""
        self._last_sent, self._last_kind = time.monotonic(), kind

    def stand_down(self) -> None:
        """The loop has latched a failsafe or is stopping: nothing left to guard."""
        self._done = True

    def start(self, offboard: object, action: object, level: Callable[[], object]) -> None:
        """offboard/action: MAVSDK's synchronous plugins; level(): sends the safe setpoint."""
        self._offboard, self._action, self._level = offboard, action, level
        self._last_sent = (
            time.monotonic()
        )  # the time before (takeoff, offboard.start) is not a stall
        self._thread = threading.Thread(target=self._run, name="graphmpc-bridge-guard", daemon=True)
        self._thread.start()

    def start_mavsdk(
        self, system: Any, level: Callable[[], AttitudeSetpoint | VelocityBodySetpoint]
    ) -> None:
        """Start on a connected mavsdk.asyncio System; level() is the setpoint to send (a level
        attitude, or standing still for a vehicle flown by body velocity)."""
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Attitude, Offboard, VelocityBodyYawspeed

        offboard = Offboard(system._system)

        def send() -> object:
            sp = level()
            if isinstance(sp, VelocityBodySetpoint):
                v = VelocityBodyYawspeed(sp.forward, sp.right, sp.down, sp.yawspeed_deg)
                return offboard.set_velocity_body(v)
            return offboard.set_attitude(Attitude(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust))

        # The synchronous plugins call MAVSDK's C library directly: they work while the loop
        # that owns the async ones is stalled.
        self.start(offboard, Action(system._system), send)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _run(self) -> None:
        tripped_at = None
        escalated = False
        polled = grace_until = time.monotonic()
        while not self._stop.wait(POLL_S):
            if self._done:
                return
            now = time.monotonic()
            if now - polled > 4 * POLL_S:
                # The guard itself was not scheduled: the whole process stalled, the loop with
                # it (MAVSDK's threads too); give the loop a tick period and a solve to resume.
                grace_until = now + 0.1
            polled = now
            if self.tripped is None:
                age = now - self._last_sent
                moving = self._last_kind in ("rates", "velocity")
                if moving and age > self.limit_s and now > grace_until:
                    what = "body rate" if self._last_kind == "rates" else "velocity"
                    self.tripped = f"bridge loop stalled (last {what} {age:.2f} s old)"
                    tripped_at = now
                    log.warning("bridge: %s: safe setpoint sent by the guard", self.tripped)
                    self._call("safe setpoint (guard)", self._level)  # type: ignore[arg-type]
            elif not escalated and tripped_at is not None and now - tripped_at > self.escalate_s:
                escalated = True
                log.warning("bridge: loop still stalled: guard commands %s", self.policy)
                if self.policy == "hold":
                    self._call("offboard.stop (guard)", lambda: self._offboard.stop())
                elif self.policy == "land":
                    self._call("action.land (guard)", lambda: self._action.land())

    @staticmethod
    def _call(what: str, fn: Callable[[], object]) -> None:
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - MAVSDK raises its own error types
            log.warning("bridge: %s failed: %s", what, e)
