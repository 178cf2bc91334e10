"""Shared by the simulator/bridge tests: free ports and a real MAVSDK connection."""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import AsyncGenerator, AsyncIterator
from typing import Any


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 nobody holds right now (bind port 0, read it back)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
