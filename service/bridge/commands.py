"""PX4 commands the loop sends through MAVSDK's async plugins: takeoff, and the failsafe's mode.

Each waits on its acknowledgement with a timeout (through `call`), never forever.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

from service.bridge.records import Telemetry

log = logging.getLogger("graphmpc.bridge")

Call = Callable[[str, Any], Awaitable[bool]]


async def takeoff(action: Any, tel: Telemetry, alt: float, stop: asyncio.Event, call: Call) -> None:
    """PX4 takeoff to `alt` m before offboard (the vehicle flies it itself); bounded by 30 s."""
    await call("set_takeoff_altitude", action.set_takeoff_altitude(alt))
    await call("arm", action.arm())
    await call("takeoff", action.takeoff())
    end = time.monotonic() + 30.0
    seen_takeoff = False
    while time.monotonic() < end and not stop.is_set():
        seen_takeoff |= tel.mode == "TAKEOFF"
        up = tel.position is not None and -tel.position[2] > alt - 0.15
        if up and (seen_takeoff and tel.mode != "TAKEOFF"):
            return
        await asyncio.sleep(0.05)
    log.warning("bridge: takeoff did not finish in 30 s; continuing")


async def failsafe_mode(
    policy: str, tel: Telemetry, offboard: Any, action: Any, call: Call
) -> None:
    """The PX4 side of a failsafe (the level setpoint is already streaming): hover stays in
    offboard on it; hold leaves offboard for Hold; land commands Land."""
    if policy == "hold":
        if tel.mode == "OFFBOARD":
            # offboard.stop() both ends MAVSDK's stream and puts PX4 in Hold.
            if not await call("offboard.stop", offboard.stop()):
                await call("action.hold", action.hold())
        elif tel.mode != "HOLD":
            await call("action.hold", action.hold())
    elif policy == "land":
        await call("action.land", action.land())


async def until_stopped(coro: Any, stop: asyncio.Event) -> Any:
    """Await coro unless `stop` is set first (then None)."""
    task = asyncio.ensure_future(coro)
    stopper = asyncio.ensure_future(stop.wait())
    done, _ = await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
    stopper.cancel()
    if task in done:
        return task.result()
    task.cancel()
    return None


async def wait_telemetry(
    tel: Telemetry, fresh_s: float, timeout: float, stop: asyncio.Event
) -> bool:
    """Wait (at most `timeout` s) until every stream the state needs is younger than fresh_s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and not stop.is_set():
        if tel.age(time.monotonic()) < fresh_s:
            return True
        await asyncio.sleep(0.02)
    return False


async def destroy(mav: Any, timeout_s: float) -> None:
    """Mavsdk.destroy(), once the MAVSDK calls still running on the loop's executor have ended.

    mavsdk.asyncio runs its blocking C calls on the loop's default executor. A call that outlived
    its asyncio timeout (offboard.stop waiting for an acknowledgement) blocks forever once Mavsdk
    is destroyed under it, and Python joins executor threads at exit: the process would hang
    there. MAVSDK times its own commands out, so waiting for them is bounded; timeout_s bounds it
    again.
    """
    try:
        await asyncio.wait_for(asyncio.get_running_loop().shutdown_default_executor(), timeout_s)
    except TimeoutError:
        log.warning("bridge: a MAVSDK call still runs after %.0f s; closing anyway", timeout_s)
    mav.destroy()
