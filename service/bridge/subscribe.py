"""MAVSDK telemetry subscriptions that keep a Telemetry record current (NED/FRD as received)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any

from service.bridge.records import Telemetry


def subscribe(
    system: Any,
    t: Telemetry,
    rate_hz: float,
    call: Callable[[str, Any], Awaitable[bool]],
) -> tuple[tuple[Any, Any], list[asyncio.Future]]:
    """((ActionAsync, OffboardAsync), the subscription tasks) for a connected system."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    tel = TelemetryAsync(system)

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
        hz = max(50.0, 2 * rate_hz)
        for name in ("position_velocity_ned", "attitude_quaternion"):
            await call(f"set_rate_{name}", getattr(tel, f"set_rate_{name}")(hz))

    tasks = [asyncio.ensure_future(c()) for c in (posvel, attitude, rates, mode, armed, rates_up)]
    return (ActionAsync(system), OffboardAsync(system)), tasks
