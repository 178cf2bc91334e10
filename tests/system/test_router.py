"""A Zenoh network on loopback: a router, two services in client mode, one client through it."""

from __future__ import annotations

import time

import pytest

from clients import UnknownInstanceError
from schemas.load import load_problem
from tests.system.zenoh_helpers import CIRCLE, connected, endpoint, free_port, router, serve

pytestmark = pytest.mark.timeout(240)

X0 = load_problem(CIRCLE).initial_state


def test_two_services_behind_a_router(tmp_path):
    yaml_text = CIRCLE.read_text()
    small = tmp_path / "small.yaml"
    small.write_text(
        yaml_text.replace("name: circle", "name: small").replace("radius: 2.0", "radius: 1.0")
    )
    r = free_port()
    via = ["--mode", "client", "--connect", endpoint(r), "--log", "warning"]
    with router(r):
        with (
            serve(str(CIRCLE), "--instance", "alpha", *via) as alpha_proc,
            serve(str(small), "--instance", "beta", *via),
        ):
            with connected(r, "alpha", "beta", timeout=30) as c:
                assert c.instances() == ["alpha", "beta"]
                a = c.solve("alpha", X0)
                b = c.solve("beta", X0)
                assert (a.instance, b.instance) == ("alpha", "beta")
                assert c.get_problem("alpha").name == "circle"
                assert c.get_problem("beta").name == "small"
                # Each answer solves its own problem: the references are circles of 2 m / 1 m.
                ra, rb = a.reference[-1]["p"], b.reference[-1]["p"]
                assert abs((ra[0] ** 2 + ra[1] ** 2) ** 0.5 - 2.0) < 1e-6
                assert abs((rb[0] ** 2 + rb[1] ** 2) ** 0.5 - 1.0) < 1e-6

                with pytest.raises(UnknownInstanceError):
                    c.solve("gamma", X0)

                # Stopping a service withdraws its alive token across the network.
                assert alpha_proc.stop() == 0
                deadline = time.monotonic() + 20
                while "alpha" in c.instances() and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert c.instances() == ["beta"]
                with pytest.raises(UnknownInstanceError):
                    c.solve("alpha", X0)
                assert c.solve("beta", X0).instance == "beta"
