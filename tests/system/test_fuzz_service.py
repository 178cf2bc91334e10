"""≥ 1,000 random and mutated messages to a live service; it must answer each and stay correct.

Determinism: the solver warm-starts from its previous solve, so after the fuzz the same request
would not give the same answer as before it (and an accepted mutated obstacle update or problem
swap changes the problem itself). Instead of bending the service, the test uses what the
protocol already offers: swapping in the original YAML compiles a fresh solver, and a fresh
solver's first answer is deterministic. So: reset, solve, fuzz, reset, solve, and the two
answers (and an in-process fresh Solver's) must agree to 1e-9.
"""

from __future__ import annotations

import json
import re

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clients import Client
from schemas.keys import JSON, key
from schemas.load import load_problem
from schemas.messages import ErrorReply, ProblemInfo, SolveReply
from tests.system.zenoh_helpers import CIRCLE, endpoint, free_port, same_solution, serve

pytestmark = pytest.mark.timeout(300)

PROBLEM = load_problem(CIRCLE)
X0 = PROBLEM.initial_state
YAML = CIRCLE.read_text()
N_MESSAGES = 1100

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**20), 10**20)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
numbers = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(10**6), 10**6)
COMPONENTS = ["R", "p", "v", "q", ""]
TOP_KEYS = ["state", "t", "obstacles", "reference", "seq", "extra"]


@st.composite
def mutated_request(draw) -> bytes:
    req: dict = {"state": {k: list(v) for k, v in X0.items()}, "t": 0.0}
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.integers(0, 6))
        if op == 0:
            req[draw(st.sampled_from(TOP_KEYS))] = draw(json_values)
        elif op == 1:
            req.pop(draw(st.sampled_from(TOP_KEYS)), None)
        elif op == 2 and isinstance(req.get("state"), dict):
            req["state"][draw(st.sampled_from(COMPONENTS))] = draw(
                st.lists(numbers, max_size=8) | json_values
            )
        elif op == 3 and isinstance(req.get("state"), dict):
            req["state"].pop(draw(st.sampled_from(COMPONENTS)), None)
        elif op == 4 and isinstance(req.get("state"), dict):
            comp = req["state"].get(draw(st.sampled_from(["R", "p", "v"])))
            if isinstance(comp, list) and comp:
                comp[draw(st.integers(0, len(comp) - 1))] = draw(numbers | json_values)
        elif op == 5:
            req["obstacles"] = [
                {
                    "name": draw(st.sampled_from(["ball", "nope", ""])),
                    "position": draw(st.lists(numbers, min_size=2, max_size=4)),
                    "velocity": draw(st.lists(numbers, min_size=3, max_size=3)),
                    **({"radius": draw(numbers)} if draw(st.booleans()) else {}),
                }
            ]
        else:
            req["t"] = draw(numbers)
    return _text_mutation(draw, json.dumps(req))


def _text_mutation(draw, text: str) -> bytes:
    op = draw(st.integers(0, 5))
    if op == 0:  # a number becomes something JSON does not have (or a string)
        lit = draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", '"x"', "null"]))
        return re.sub(r"-?\d+\.\d+", lit, text, count=1).encode()
    if op == 1:  # truncated
        return text[: draw(st.integers(0, len(text)))].encode()
    if op == 2:  # a stray byte
        i = draw(st.integers(0, len(text)))
        return text[:i].encode() + draw(st.binary(min_size=1, max_size=3)) + text[i:].encode()
    return text.encode()  # often still valid: the service must solve it and stay sane


@st.composite
def mutated_obstacles(draw) -> bytes:
    body = {
        "obstacles": [
            {
                "name": draw(st.sampled_from(["ball", "nope"])),
                "position": draw(st.lists(numbers, max_size=4)),
            }
        ]
    }
    if draw(st.booleans()):
        body = draw(json_values)
    return _text_mutation(draw, json.dumps(body))


@st.composite
def mutated_problem(draw) -> bytes:
    lines = YAML.splitlines()
    i = draw(st.integers(0, len(lines) - 1))
    lines[i] = draw(
        st.sampled_from(["", "bogus: 1", "  - {type: cbf}", lines[i].replace("0", "-")])
    )
    return json.dumps({"yaml": "\n".join(lines)}).encode()


def _pick(i: int):
    """(suffix, payload) by percentile: mostly solves; 3 % swaps (a valid one compiles a graph)."""
    if i < 3:
        return st.tuples(st.just("problem"), mutated_problem())
    if i < 6:
        return st.tuples(st.just("problem"), st.binary(max_size=40))
    if i < 16:
        return st.tuples(st.just("solve"), st.binary(max_size=120))
    if i < 26:
        return st.tuples(st.just("solve"), json_values.map(lambda v: json.dumps(v).encode()))
    if i < 76:
        return st.tuples(st.just("solve"), mutated_request())
    if i < 88:
        return st.tuples(st.just("state"), mutated_request() | st.binary(max_size=60))
    return st.tuples(st.just("obstacles"), mutated_obstacles())


messages = st.integers(0, 99).flatmap(_pick)


def test_fuzz_then_same_answer():
    from service.solver import Solver

    port = free_port()
    with serve(str(CIRCLE), "--listen", endpoint(port), "--log", "error") as proc:
        with Client(endpoint(port), timeout=30) as client:
            client.wait_for("circle")
            client.swap_problem("circle", YAML)
            before = client.solve("circle", X0, t=0.0)
            assert same_solution(before, Solver(PROBLEM).solve(X0, 0.0))

            counts = {"sent": 0, "ok": 0, "err": 0}
            codes: set[str] = set()

            @settings(
                max_examples=N_MESSAGES,
                deadline=None,
                database=None,
                derandomize=True,
                suppress_health_check=list(HealthCheck),
            )
            @given(messages)
            def one(message: tuple[str, bytes]) -> None:
                suffix, payload = message
                counts["sent"] += 1
                k = key("circle", suffix)
                if suffix in ("state", "obstacles"):
                    client.session.put(k, payload, encoding=JSON)
                    return
                replies = list(client.session.get(k, payload=payload, encoding=JSON, timeout=30))
                assert len(replies) == 1, (payload, replies)
                r = replies[0]
                if r.ok is not None:
                    counts["ok"] += 1
                    model = SolveReply if suffix == "solve" else ProblemInfo
                    model.model_validate_json(r.ok.payload.to_bytes())
                else:
                    counts["err"] += 1
                    err = ErrorReply.model_validate_json(r.err.payload.to_bytes())
                    codes.add(err.code)
                    assert err.code not in ("internal", "busy"), (payload, err)

            one()
            assert counts["sent"] >= 1000, counts
            assert counts["err"] > 100 and counts["ok"] > 10, counts  # both paths exercised
            assert {"invalid_json", "invalid_request", "non_finite"} <= codes, codes

            client.swap_problem("circle", YAML)  # fresh solver: no warm start, no estimates
            after = client.solve("circle", X0, t=0.0)
            assert same_solution(before, after), (before.cost, after.cost)
        assert proc.popen.poll() is None, proc.log()  # still up
