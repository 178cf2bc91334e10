"""Fixtures for the system tests: free ports, a served circle instance, a simulated vehicle.

Everything started here is stopped here, by its PID or its own close(); only 127.0.0.1 is used.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from service.processes import endpoint, free_port, free_udp_port
from tests.system.zenoh_helpers import CIRCLE, serve


@pytest.fixture
def tcp_port() -> int:
    """A TCP port on 127.0.0.1 nobody holds right now."""
    return free_port()


@pytest.fixture
def udp_port() -> int:
    """A UDP port on 127.0.0.1 nobody holds right now."""
    return free_udp_port()


@pytest.fixture(scope="module")
def circle_port() -> Iterator[int]:
    """`graphmpc serve problems/circle.yaml` in a subprocess for the module; yields its port."""
    p = free_port()
    with serve(str(CIRCLE), "--listen", endpoint(p), "--log", "warning"):
        yield p


@pytest.fixture
def simulator(udp_port: int) -> Iterator[tuple[object, int]]:
    """The simulated vehicle of circle.yaml sending to udp_port; yields (vehicle, port)."""
    from schemas.load import load_problem
    from service.sim.vehicle import SimVehicle

    vehicle = SimVehicle.from_problem(load_problem(CIRCLE), target=f"127.0.0.1:{udp_port}")
    with vehicle:
        yield vehicle, udp_port
