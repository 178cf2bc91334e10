"""clients.Client against an in-process Service (real Zenoh sessions on loopback)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from clients import (
    Client,
    GraphmpcError,
    ReplyTimeoutError,
    UnknownInstance,
    UnknownInstanceError,
    _error_of,
)
from schemas.load import load_problem
from schemas.messages import ErrorReply
from schemas.session import ConfigError
from tests.system.zenoh_helpers import CIRCLE, connected, endpoint, free_port

pytestmark = pytest.mark.timeout(120)

PROBLEM = load_problem(CIRCLE)
X0 = PROBLEM.initial_state
YAML = CIRCLE.read_text()


@pytest.fixture(scope="module")
def port():
    from service.server import Service

    p = free_port()
    with Service([("one", PROBLEM, YAML), ("two", PROBLEM, YAML)], listen=[endpoint(p)]):
        yield p


@pytest.fixture(scope="module")
def client(port):
    with connected(port, "one", timeout=20) as c:
        yield c


def test_errors_carry_the_error_reply():
    err = GraphmpcError.from_reply(ErrorReply(code="busy", message="full", path=None), "one")
    assert (err.code, err.message, err.path, err.instance) == ("busy", "full", None, "one")
    assert str(err) == "one: busy: full"
    unknown = GraphmpcError.from_reply(ErrorReply(code="unknown_instance", message="m"))
    assert isinstance(unknown, UnknownInstanceError) and UnknownInstance is UnknownInstanceError
    assert isinstance(_error_of(b"Timeout", "x"), ReplyTimeoutError)  # zenoh's own timeout
    assert _error_of(b"\xff garbage", "x").code == "internal"


def test_discovery(client):
    assert client.instances() == ["one", "two"]
    assert client.is_alive("one") and not client.is_alive("three")
    with pytest.raises(UnknownInstanceError):
        client.wait_for("three", timeout=0.5)


def test_solve_takes_numpy_and_tuples(client):
    state = {"R": (1.0, 0.0, 0.0, 0.0), "p": np.array([2.0, 0.0, 1.0]), "v": [0, 1.5, 0]}
    reply = client.solve("two", state, t=0.5, obstacles=[{"name": "ball", "position": [0, 2, 1]}])
    assert reply.instance == "two" and reply.t == 0.5


def test_detail_levels_and_the_full_plan_published_behind_each(client):
    heard: list = []
    # ours are at t < 0.5: the test before solved "two" at t = 0.5, and under load its plan
    # reached this subscriber after the 0.3 s wait (a fresh clone, Dec 21 05:19)
    plans: list = []
    with client.subscribe_plan("two", heard.append):
        time.sleep(0.3)  # the subscriber is known to the service before the first solve
        replies = {
            d: client.solve("two", X0, t=0.05 * i, detail=d)
            for i, d in enumerate(("full", "plan", "first_control"))
        }
        deadline = time.monotonic() + 10
        while len(plans := [p for p in heard if p.t < 0.5]) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
    full, plan, first = replies["full"], replies["plan"], replies["first_control"]
    steps = PROBLEM.horizon.steps
    assert (full.detail, len(full.controls), len(full.states)) == ("full", steps, steps + 1)
    assert full.residuals and full.reference
    assert (plan.detail, len(plan.controls), len(plan.states)) == ("plan", steps, steps + 1)
    assert (first.detail, len(first.controls), first.states) == ("first_control", 1, [])
    for low in (plan, first):
        assert (low.residuals, low.reference, low.constraints) == ({}, [], [])
        assert low.status in ("ok", "converged") and low.catalogue_id == full.catalogue_id
    # the dashboard's copy of every one is the full plan, in the order of the replies
    assert [p.t for p in plans] == [0.0, 0.05, 0.1]
    assert all(p.detail == "full" and p.seq == 0 and p.residuals for p in plans)
    assert plans[0].model_dump(exclude={"seq"}) == full.model_dump()
    assert plans[2].controls[:1] == first.controls and len(plans[2].states) == steps + 1


def test_unknown_instance_and_bad_input(client):
    with pytest.raises(UnknownInstanceError) as e:
        client.solve("three", X0)
    assert e.value.code == "unknown_instance" and e.value.instance == "three"
    with pytest.raises(GraphmpcError) as e:
        client.solve("one", {"R": [1, 0, 0, 0], "p": [0, 0, 0]})
    assert (e.value.code, e.value.path) == ("invalid_request", "state.v")
    with pytest.raises(ValueError):  # rejected before it is sent: the models are shared
        client.solve("one", {**X0, "p": [float("nan"), 0, 0]})


def test_timeout(client):
    with pytest.raises(ReplyTimeoutError) as e:
        client.solve("one", X0, timeout=0.0005)  # far below one solve
    assert e.value.code == "timeout"
    assert client.solve("one", X0).status in ("ok", "converged")  # and nothing is stuck


def test_stream_and_subscribe_all_instances(client):
    seen, done = [], threading.Event()

    def on_plan(plan):
        seen.append((plan.instance, plan.seq))
        if {("one", 1), ("two", 1)} <= set(seen):
            done.set()

    with client.subscribe_plan("*", on_plan):
        time.sleep(0.3)
        with client.stream_state("one") as a, client.stream_state("two") as b:
            assert a.send(X0, t=0.0) == 0 and b.send(X0, t=0.0) == 0
            time.sleep(0.2)
            assert a.send(X0, t=0.05) == 1 and b.send(X0, t=0.05) == 1
            assert done.wait(30), seen


def test_no_service_there():
    t = time.monotonic()
    with pytest.raises(ConfigError):
        Client(endpoint(free_port()))
    assert time.monotonic() - t < 30
