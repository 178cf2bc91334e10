"""`graphmpc serve` over real Zenoh: a service subprocess, clients in this process."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from clients import Client, GraphmpcError
from schemas.keys import JSON, key
from schemas.load import load_problem
from schemas.messages import ErrorReply, SolveRequest
from schemas.session import open_session, zenoh_config
from tests.system.zenoh_helpers import CIRCLE, connected, endpoint, free_port, same_solution

pytestmark = pytest.mark.timeout(240)

PROBLEM = load_problem(CIRCLE)
X0 = PROBLEM.initial_state
YAML = CIRCLE.read_text()


@pytest.fixture(scope="module")
def port(circle_port):
    return circle_port


@pytest.fixture(scope="module")
def client(port):
    with connected(port, "circle", timeout=20.0) as c:
        yield c


@pytest.fixture(scope="module")
def raw(port):
    """A bare zenoh session: what a client in another language does."""
    session = open_session(zenoh_config(mode="client", connect=[endpoint(port)]))
    yield session
    session.close()


def reset(client: Client) -> None:
    # Swapping in the same YAML compiles a fresh solver: no warm start, no obstacle estimates.
    client.swap_problem("circle", YAML)


def raw_query(session: zenoh.Session, payload: bytes, instance: str = "circle", suffix="solve"):
    replies = list(session.get(key(instance, suffix), payload=payload, encoding=JSON, timeout=20))
    assert len(replies) == 1, replies
    r = replies[0]
    if r.ok is not None:
        assert str(r.ok.encoding) == JSON
        return "ok", json.loads(r.ok.payload.to_bytes())
    assert str(r.err.encoding) == JSON
    return "err", ErrorReply.model_validate_json(r.err.payload.to_bytes())


# ------------------------------------------------------------------------------------ solve


def test_solve_matches_in_process_solver(client):
    from service.solver import Solver

    reset(client)
    reply = client.solve("circle", X0, t=0.0)
    expected = Solver(PROBLEM).solve(X0, 0.0)
    assert reply.instance == "circle"
    assert reply.status in ("ok", "converged")
    assert len(reply.states) == PROBLEM.horizon.steps + 1
    assert same_solution(reply, expected), (reply.cost, expected.cost)
    assert set(reply.residuals) == set(expected.residuals)


def test_raw_json_query(raw):
    status, body = raw_query(raw, json.dumps({"state": X0, "t": 0.1}).encode())
    assert status == "ok"
    assert body["instance"] == "circle" and body["t"] == 0.1
    assert len(body["controls"]) == PROBLEM.horizon.steps


BAD = {
    "not json": (b"this is not json", "invalid_json", None),
    "not utf-8": (b"\xff\xfe\x00", "invalid_json", None),
    "empty": (b"", "invalid_json", None),
    "array": (b"[1, 2, 3]", "invalid_request", None),
    "extra key": (json.dumps({"state": X0, "bogus": 1}).encode(), "invalid_request", "bogus"),
    "no state": (b'{"t": 0}', "invalid_request", "state"),
    "t string": (json.dumps({"state": X0, "t": "soon"}).encode(), "invalid_request", "t"),
    "unknown component": (
        json.dumps({"state": {**X0, "q": [1.0]}}).encode(),
        "unknown_component",
        "state.q",
    ),
    "missing component": (
        json.dumps({"state": {"R": X0["R"], "p": X0["p"]}}).encode(),
        "invalid_request",
        "state.v",
    ),
    "wrong length": (
        json.dumps({"state": {**X0, "p": [1.0, 2.0]}}).encode(),
        "invalid_request",
        "state.p",
    ),
    "NaN": (
        b'{"state": {"R": [1, 0, 0, 0], "p": [0, NaN, 1], "v": [0, 0, 0]}}',
        "non_finite",
        "state.p[1]",
    ),
    "inf": (
        b'{"state": {"R": [1, 0, 0, 0], "p": [0, 0, 1], "v": [1e999, 0, 0]}}',
        "non_finite",
        "state.v[0]",
    ),
    "quaternion": (
        json.dumps({"state": {**X0, "R": [0.9, 0.1, 0.0, 0.0]}}).encode(),
        "not_unit_quaternion",
        "state.R",
    ),
    "unknown obstacle": (
        json.dumps({"state": X0, "obstacles": [{"name": "nope", "position": [0, 0, 0]}]}).encode(),
        "unknown_obstacle",
        "obstacles[0].name",
    ),
    "short reference": (
        json.dumps({"state": X0, "reference": [X0]}).encode(),
        "invalid_request",
        "reference",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_request_replies_error(raw, case):
    payload, code, path = BAD[case]
    status, err = raw_query(raw, payload)
    assert status == "err", err
    assert err.code == code, err
    assert err.path == path, err
    assert err.message


def test_error_reaches_client_as_exception(client):
    with pytest.raises(GraphmpcError) as e:
        client.solve("circle", {**X0, "R": [2.0, 0.0, 0.0, 0.0]})
    assert (e.value.code, e.value.path) == ("not_unit_quaternion", "state.R")


def test_unknown_instance(raw, client):
    status, err = raw_query(raw, json.dumps({"state": X0}).encode(), instance="nobody")
    assert status == "err" and err.code == "unknown_instance"
    assert "circle" in err.message  # says who is alive
    with pytest.raises(GraphmpcError) as e:
        client.get_problem("nobody")
    assert e.value.code == "unknown_instance"


# ------------------------------------------------------------------------ state -> plan


def test_state_stream_publishes_plans(client):
    plans, done = [], threading.Event()

    def on_plan(plan):
        plans.append(plan)
        if plan.seq == 4:
            done.set()

    with client.subscribe_plan("circle", on_plan), client.stream_state("circle") as stream:
        time.sleep(0.3)  # the subscription reaches the service before the first put
        for i in range(5):
            stream.send(X0, t=0.05 * i)
            time.sleep(0.1)
        assert done.wait(30), [p.seq for p in plans]
    assert plans[-1].seq == 4 and plans[-1].instance == "circle"
    assert all(p.status in ("ok", "converged") for p in plans)
    assert [p.seq for p in plans] == sorted(p.seq for p in plans)


def test_state_backlog_newest_wins(client):
    plans, done = [], threading.Event()

    def on_plan(plan):
        plans.append(plan.seq)
        if plan.seq == 49:
            done.set()

    with client.subscribe_plan("circle", on_plan), client.stream_state("circle") as stream:
        time.sleep(0.3)
        for i in range(50):  # a burst far faster than one solve
            stream.send(X0, t=0.0, seq=i)
        assert done.wait(30), plans
        time.sleep(0.3)  # nothing older may arrive after the newest
    assert plans[-1] == 49
    assert len(plans) < 50, "a backlog was solved instead of dropped"
    assert plans == sorted(plans)


def test_bad_state_put_reports_on_error_key(client):
    errors, done = [], threading.Event()

    def on_error(err):
        errors.append(err)
        done.set()

    with client.subscribe_plan("circle", lambda p: None, on_error=on_error):
        time.sleep(0.3)
        client.session.put(key("circle", "state"), b'{"state": {"q": [1]}}', encoding=JSON)
        assert done.wait(20)
    assert errors[0].code == "unknown_component" and errors[0].path == "state.q"


# ---------------------------------------------------------------------------- obstacles


def test_obstacle_update_changes_the_answer(client):
    reset(client)
    before = client.solve("circle", X0, t=0.0)
    assert before.obstacles[0].positions[0] == pytest.approx([0.0, 2.0, 1.0])
    reset(client)
    # Put the ball right ahead of the vehicle (it starts at [2, 0, 1] flying +y).
    client.set_obstacles("circle", [{"name": "ball", "position": [2.0, 0.6, 1.0]}])
    for _ in range(50):  # the put and the query travel separately: wait until it took effect
        after = client.solve("circle", X0, t=0.0)
        if after.obstacles[0].positions[0] == pytest.approx([2.0, 0.6, 1.0]):
            break
        reset(client)
        client.set_obstacles("circle", [{"name": "ball", "position": [2.0, 0.6, 1.0]}])
        time.sleep(0.1)
    assert after.obstacles[0].positions[0] == pytest.approx([2.0, 0.6, 1.0])
    moved = max(
        abs(a - b)
        for xa, xb in zip(before.states, after.states, strict=True)
        for a, b in zip(xa["p"], xb["p"], strict=True)
    )
    assert moved > 1e-3, "moving the ball onto the path did not change the plan"
    reset(client)


def test_bad_obstacle_put_reports_on_error_key(client):
    errors, done = [], threading.Event()
    with client.subscribe_plan(
        "circle", lambda p: None, on_error=lambda e: (errors.append(e), done.set())
    ):
        time.sleep(0.3)
        client.set_obstacles("circle", [{"name": "nope", "position": [0, 0, 0]}])
        assert done.wait(20)
    assert errors[0].code == "unknown_obstacle" and errors[0].path == "obstacles[0].name"


# ------------------------------------------------------------------------------ problem


def test_get_problem(client):
    reset(client)
    info = client.get_problem("circle")
    assert info.instance == "circle" and info.name == "circle"
    assert info.yaml == YAML
    assert info.state == {"R": "SO3", "p": "R3", "v": "R3"}
    assert info.controls == {"omega": 3, "thrust": 1}
    assert info.steps == PROBLEM.horizon.steps
    assert "dynamics[0]" in info.factors and any(f.startswith("vcbf[ball]") for f in info.factors)


def test_swap_good_then_bad_keeps_the_good(client):
    short = YAML.replace("horizon: {steps: 20, dt: 0.05}", "horizon: {steps: 10, dt: 0.05}")
    assert short != YAML
    try:
        info = client.swap_problem("circle", short)
        assert info.steps == 10
        assert len(client.solve("circle", X0).states) == 11

        bad = short.replace("alpha: 2.0", "alpha: -1.0")
        with pytest.raises(GraphmpcError) as e:
            client.swap_problem("circle", bad)
        assert e.value.code == "invalid_problem"
        assert e.value.path is not None and e.value.path.endswith(".alpha")
        assert "alpha" in e.value.message

        with pytest.raises(GraphmpcError) as e:
            client.swap_problem("circle", "name: [unclosed")
        assert e.value.code == "invalid_problem" and "YAML" in e.value.message

        with pytest.raises(GraphmpcError) as e:  # not a ProblemSwap at all
            client.request("circle", "problem", b'{"yml": "x"}')
        assert e.value.code == "invalid_request"

        assert client.get_problem("circle").steps == 10  # the good one is still in force
        assert len(client.solve("circle", X0).states) == 11
    finally:
        client.swap_problem("circle", YAML)


# --------------------------------------------------------------------------------- load


def test_concurrent_clients_get_their_own_answers(port):
    """4 clients, each its own session and x0: every reply solves that client's x0."""
    failures: list[str] = []

    def hammer(i: int) -> None:
        x0 = {**X0, "p": [2.0, 0.0, 1.0 + 0.1 * i]}
        try:
            with Client(endpoint(port), timeout=60.0) as c:
                for n in range(8):
                    r = c.solve("circle", x0, t=0.05 * n)
                    if r.states[0]["p"] != pytest.approx(x0["p"], abs=1e-4) or r.status not in (
                        "ok",
                        "converged",
                    ):
                        failures.append(f"client {i}: {r.status} {r.states[0]['p']}")
        except Exception as e:  # busy is allowed by policy, but not with 4 clients and queue 16
            failures.append(f"client {i}: {e!r}")

    threads = [threading.Thread(target=hammer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not failures, failures


def test_in_process_api_solve_matches_wire(client):
    reset(client)
    wire = client.solve("circle", X0, t=0.0)
    from service.server import Service

    p = free_port()
    with Service([("local", PROBLEM, YAML)], listen=[endpoint(p)]) as svc:
        inst = svc.instances["local"]
        assert inst.problem.name == "circle"
        local = inst.solve(SolveRequest(state=X0, t=0.0))
        assert local.instance == "local"
        assert same_solution(local, wire)


HOSTILE_EXPRESSIONS = [
    "__import__('os').system('true')",
    "().__class__",
    "v.__dict__",
    "10**10**10",
    "(" * 10000 + "v" + ")" * 10000,
    "lambda: 1",
    "thrst * e3",
]


@pytest.mark.parametrize("expr", HOSTILE_EXPRESSIONS)
def test_swap_with_a_hostile_expression_is_refused_and_the_old_problem_serves(client, expr):
    reset(client)
    hostile = YAML.replace(
        "model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}",
        "model: {type: expression, parameters: {m: 1.0, g: 9.81}, position: p, "
        "dynamics: {R: omega, p: v, v: " + json.dumps(expr) + "}}",
    )
    assert hostile != YAML
    with pytest.raises(GraphmpcError) as e:
        client.swap_problem("circle", hostile)
    # 20,001 tokens are over the service's expression limit before the parser sees them
    assert e.value.code in ("invalid_problem", "limit_exceeded")
    assert "model.dynamics.v" in (e.value.path or "") + e.value.message
    assert client.get_problem("circle").yaml == YAML
    assert client.solve("circle", X0).status in ("ok", "converged")
