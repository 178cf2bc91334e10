"""Issue 11 as a hostile client tried it: raw zenoh-python against `graphmpc serve circle.yaml`.

Each payload is the issue's own. Every bad query gets exactly one ErrorReply naming the field,
every bad put one error publication, no reply is `internal`, and afterwards the service still
solves as a fresh solver does (the old problem kept through every refused swap).
"""

from __future__ import annotations

import json
import math
import threading

import pytest
import yaml

from schemas import keys
from schemas.keys import ERROR, JSON, SOLVE, STATE, SWAP, key
from schemas.load import MAX_DEPTH, load_problem
from schemas.messages import ErrorReply, ProblemInfo
from schemas.session import open_session, zenoh_config
from tests.system.zenoh_helpers import CIRCLE, connected, endpoint, same_solution

pytestmark = pytest.mark.timeout(240)

PROBLEM = load_problem(CIRCLE)
X0 = PROBLEM.initial_state
YAML = CIRCLE.read_text()
SURROGATE_STATE = b'{"state": {"R": [1, 0, 0, 0], "p": [0, 0, 1], "v": [0, 0, 0], "\\ud800": [1]}}'
BIG_INT_STATE = (
    b'{"state": {"R": [1, 0, 0, 0], "p": [' + b"1" * 4400 + b', 0, 1], "v": [0, 0, 0]}, "t": 0}'
)


@pytest.fixture(scope="module")
def raw(circle_port):
    session = open_session(zenoh_config(mode="client", connect=[endpoint(circle_port)]))
    yield session
    session.close()


@pytest.fixture(scope="module")
def client(circle_port):
    with connected(circle_port, "circle", timeout=30.0) as c:
        yield c


def query(session, suffix: str, payload: bytes) -> tuple[str, object]:
    replies = list(session.get(key("circle", suffix), payload=payload, encoding=JSON, timeout=30))
    assert len(replies) == 1, (payload[:200], replies)  # never silence
    r = replies[0]
    if r.ok is not None:
        return "ok", json.loads(r.ok.payload.to_bytes())
    err = ErrorReply.model_validate_json(r.err.payload.to_bytes())
    assert err.code != "internal", err
    return "err", err


@pytest.fixture(scope="module")
def swap_suffix(raw) -> str:
    """`problem/swap` (issue 11); `problem` on a service from before the key moved."""
    body = json.dumps({"yaml": YAML}).encode()
    replies = list(raw.get(key("circle", SWAP), payload=body, encoding=JSON, timeout=5))
    return SWAP if replies and replies[0].ok is not None else keys.PROBLEM


def swap(raw, swap_suffix: str, data_or_text) -> tuple[str, object]:
    text = data_or_text if isinstance(data_or_text, str) else yaml.safe_dump(data_or_text)
    return query(raw, swap_suffix, json.dumps({"yaml": text}).encode())


# ------------------------------------------------------------- item 2: silence -> a reply


def test_lone_surrogate_state_key_query_gets_an_error_reply(raw):
    status, err = query(raw, SOLVE, SURROGATE_STATE)
    assert status == "err"
    assert (err.code, err.path) == ("invalid_request", "state.\\ud800")


def test_lone_surrogate_state_put_publishes_an_error(raw):
    got: list[ErrorReply] = []
    seen = threading.Event()

    def on_error(sample):
        got.append(ErrorReply.model_validate_json(sample.payload.to_bytes()))
        seen.set()

    sub = raw.declare_subscriber(key("circle", ERROR), on_error)
    try:
        for _ in range(10):  # a few tries: the subscription needs a moment to reach the router
            raw.put(key("circle", STATE), SURROGATE_STATE, encoding=JSON)
            if seen.wait(1.0):
                break
        assert got, "no error publication for the bad put"
        assert (got[0].code, got[0].path) == ("invalid_request", "state.\\ud800")
    finally:
        sub.undeclare()


# -------------------------------------------------------- item 3: internal -> invalid_*


def test_4400_digit_integer_in_state_is_non_finite(raw):
    status, err = query(raw, SOLVE, BIG_INT_STATE)
    assert status == "err"
    assert (err.code, err.path) == ("non_finite", "state.p[0]")


def test_1000_deep_yaml_swap_is_an_invalid_problem(raw, swap_suffix):
    for depth in (1000, 20_000):
        text = YAML + "\nextra: " + "[" * depth + "]" * depth + "\n"
        status, err = swap(raw, swap_suffix, text)
        assert status == "err" and err.code == "invalid_problem", err
        assert f"nested deeper than {MAX_DEPTH} levels" in err.message


def test_unreadable_yaml_values_in_a_swap_are_invalid_problems(raw, swap_suffix):
    # the first found by the fuzz (it came back `internal`): a 4,400-digit integer as the name
    for text in (
        YAML.replace("name: circle", "name: " + "1" * 4400),
        YAML.replace("name: circle", "name: circle\nwhen: 2001-13-45"),
        YAML.replace("mass: 1.0", "mass: !!float x"),
    ):
        status, err = swap(raw, swap_suffix, text)
        assert status == "err" and err.code == "invalid_problem", err


# ----------------------------------------------------------- item 6: lax types refused


@pytest.mark.parametrize(
    ("body", "path"),
    [
        ({"state": X0, "t": "0.5"}, "t"),
        ({"state": X0, "t": True}, "t"),
        ({"state": {**X0, "p": ["2", "0", "1"]}}, "state.p[0]"),
        ({"state": {**X0, "p": [True, 0, 1]}}, "state.p[0]"),
    ],
)
def test_lax_types_are_refused_on_the_wire(raw, body, path):
    status, err = query(raw, SOLVE, json.dumps(body).encode())
    assert status == "err"
    assert (err.code, err.path) == ("invalid_request", path), err


# ----------------------------------------------------- item 5: non-finite swaps refused


def _edit(**where):
    ((path, value),) = where.items()
    data = yaml.safe_load(YAML)
    node = data
    parts = path.split("__")
    for p in parts[:-1]:
        node = node[int(p)] if p.isdigit() else node[p]
    node[int(parts[-1]) if parts[-1].isdigit() else parts[-1]] = value
    return data


def _with_geofence(geofence: dict) -> dict:
    data = yaml.safe_load(YAML)
    data["geofence"] = geofence
    data["factors"].append({"type": "geofence", "alpha": 1.0, "sigma": 0.1})
    return data


INF, NAN = math.inf, math.nan
SWAPS = {
    "mass .inf": (_edit(model__mass=INF), "model.mass"),
    "obstacle radius .inf": (_edit(obstacles__0__radius=INF), "obstacles[0].radius"),
    "obstacle radius 1e300": (_edit(obstacles__0__radius=1e300), "obstacles[0].radius"),
    "reference radius .inf": (_edit(reference__radius=INF), "reference.radius"),
    "height .nan": (_edit(reference__height=NAN), "reference.height"),
    "center [.nan, .nan]": (_edit(reference__center=[NAN, NAN]), "reference.center[0]"),
    "yaw .nan": (_edit(reference__yaw=NAN), "reference.yaw"),
    "speed 1e308": (_edit(reference__speed=1e308), "reference.speed"),
    "vcbf sigma .inf": (_edit(factors__6__sigma=INF), "factors[6].sigma"),
    "vcbf alpha .inf": (_edit(factors__6__alpha=INF), "factors[6].alpha"),
    "vcbf margin .inf": (_edit(factors__6__margin=INF), "factors[6].margin"),
    "initial_sigma .inf": (_edit(solver__initial_sigma=INF), "solver.initial_sigma"),
    "deadline_ms .inf": (_edit(solver__deadline_ms=INF), "solver.deadline_ms"),
    "box max .inf": (
        _with_geofence({"type": "box", "min": [-5, -5, 0], "max": [5, 5, INF]}),
        "geofence.max[2]",
    ),
    "plane offset .nan": (
        _with_geofence({"type": "halfspaces", "planes": [{"normal": [0, 0, 1], "offset": NAN}]}),
        "geofence.planes[0].offset",
    ),
}


@pytest.mark.parametrize("case", list(SWAPS))
def test_non_finite_swap_is_refused_naming_the_field(raw, swap_suffix, case):
    data, path = SWAPS[case]
    assert yaml.safe_load(YAML)["factors"][6]["type"] == "vcbf"
    status, err = swap(raw, swap_suffix, data)
    assert status == "err", f"{case} was swapped in"
    assert (err.code, err.path) == ("invalid_problem", path), err


# ------------------------------------------------------------------- and then: still sane


def test_after_every_hostile_input_the_old_problem_solves_as_a_fresh_solver(raw, client):
    from service.solver import Solver

    status, info = query(raw, keys.PROBLEM, b"")
    assert status == "ok"
    assert ProblemInfo.model_validate(info).yaml == YAML  # every refused swap kept the old one
    client.swap_problem("circle", YAML)  # a fresh solver: no warm start from the tests above
    reply = client.solve("circle", X0, t=0.0)
    assert same_solution(reply, Solver(PROBLEM).solve(X0, 0.0))
