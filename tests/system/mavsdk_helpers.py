"""Shared by the simulator/bridge tests: free ports, a bridge flying the simulated vehicle in
this process, and a real MAVSDK connection."""

from __future__ import annotations

import asyncio
import contextlib
import gc
from collections.abc import AsyncGenerator, AsyncIterator, Callable, Iterator
from typing import Any

from service.processes import free_udp_port as free_udp_port  # re-exported for the tests


@contextlib.contextmanager
def bridged_vehicle(
    problem: Any,
    solve: Callable[[Any], Any],
    *,
    vehicle: dict[str, Any] | None = None,
    **bridge_kw: Any,
) -> Iterator[tuple[Any, Any]]:
    """(SimVehicle, BridgeHandle): the simulated vehicle of `problem` (airborne unless `vehicle`
    says otherwise) on a free 127.0.0.1 UDP port, and a bridge of instance "circle" flying it
    with `solve` and `bridge_kw`; on exit the bridge is stopped, then the vehicle."""
    from service.bridge import start_bridge
    from service.sim.vehicle import SimVehicle

    port = free_udp_port()
    options = {"airborne": True, **(vehicle or {})}
    # the heap a long pytest worker has grown (every earlier test's compiled problems) out of
    # the collector's way while a real-time loop flies: frozen, no gen-2 pass walks it mid-flight
    # (gen-2 pauses of 0.1-1.1 s were measured in the suite's workers on Dec 21; a fresh clone's
    # bridge test at 08:21 held after 10 deadlines missed in a row, its whole process stalled
    # for about a second, cause not proven); thawed after, for the collector to take again
    gc.freeze()
    veh = SimVehicle.from_problem(problem, target=f"127.0.0.1:{port}", **options).start()
    try:
        handle = start_bridge(solve, problem, "circle", f"udpin://127.0.0.1:{port}", **bridge_kw)
    except BaseException:
        veh.stop()
        gc.unfreeze()
        raise
    try:
        yield veh, handle
    finally:
        handle.stop()
        veh.stop()
        gc.unfreeze()


@contextlib.asynccontextmanager
async def mavsdk_system(port: int, timeout_s: float = 15.0) -> AsyncIterator[tuple[Any, Any]]:
    """(Mavsdk, System) listening on udpin://127.0.0.1:port; destroyed on exit."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    mav = Mavsdk(cfg)
    try:
        await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mav.first_autopilot(timeout_s=timeout_s)
        assert system is not None, "no autopilot discovered"
        yield mav, system
    finally:
        mav.destroy()


async def first(gen: AsyncGenerator[Any, None], timeout: float = 5.0) -> Any:
    """The next value of a MAVSDK subscription (closing the subscription afterwards)."""

    async def take() -> Any:
        async for x in gen:
            return x

    try:
        return await asyncio.wait_for(take(), timeout)
    finally:
        await gen.aclose()


async def wait_until(gen: AsyncGenerator[Any, None], pred: Any, timeout: float) -> Any:
    """The first value of a subscription for which pred holds, or TimeoutError."""

    async def take() -> Any:
        async for x in gen:
            if pred(x):
                return x

    try:
        return await asyncio.wait_for(take(), timeout)
    finally:
        await gen.aclose()
