"""SolveRequest.detail: what each level's reply carries, built from the service's own reply
without validation, and the Plan's JSON made from a full reply's without encoding it again."""

from __future__ import annotations

import json
import typing

import pytest
from pydantic import ValidationError

from clients import solve_body
from schemas.messages import (
    DETAILS,
    ConstraintReport,
    ObstaclePrediction,
    Plan,
    SolveReply,
    SolveRequest,
    StateUpdate,
)
from service.errors import InputError
from service.server.codec import decode, encode, plan_json, reply_at

N = 4
DROPPED = {"reference": [], "obstacles": [], "residuals": {}, "constraints": []}


def _reply() -> SolveReply:
    """A full reply shaped as the service builds one (constructed, as the solver does)."""
    point = {"R": [1.0, 0.0, 0.0, 0.0], "p": [2.0, 0.0, 1.0], "v": [0.0, 1.5, 0.0]}
    return SolveReply.model_construct(
        status="constraint_violation",
        t=0.25,
        controls=[{"thrust": [9.8 + k], "omega": [0.0, 0.1 * k, 0.0]} for k in range(N)],
        states=[{**point, "p": [2.0, 0.1 * k, 1.0]} for k in range(N + 1)],
        reference=[point] * (N + 1),
        obstacles=[
            ObstaclePrediction.model_construct(
                name="ball", shape="sphere", radius=0.3, margin=0.1, positions=[[0, 2, 1]] * 5
            )
        ],
        cost=1.5,
        iterations=2,
        solve_ms=3.25,
        residuals={f"dynamics[{k}]": 0.01 * k for k in range(N)} | {"vcbf[ball][1]": 2.0},
        constraints=[
            ConstraintReport.model_construct(
                name="vcbf[ball][1]", kind="vcbf", violation=0.2, multiplier=1.0
            )
        ],
        dynamics_defect=1e-3,
        dynamics_defect_step=2,
        message="vcbf[ball][1] violated",
        catalogue_id="abc123",
        instance="circle",
    )


def test_full_is_the_reply_itself_and_encodes_as_before():
    reply = _reply()
    assert reply_at(reply, "full") is reply
    data = json.loads(encode(reply))
    assert data["detail"] == "full" and len(data["controls"]) == N and data["residuals"]
    # every field a client reads is there, as the schema requires, and it validates
    assert SolveReply.model_validate(data).model_dump() == data


@pytest.mark.parametrize("detail", ["plan", "first_control"])
def test_lower_levels_keep_every_field_and_empty_only_what_they_drop(detail):
    reply = _reply()
    data = json.loads(encode(reply_at(reply, detail)))
    full = json.loads(encode(reply))
    assert set(data) == set(full) == set(SolveReply.model_fields)
    assert data["detail"] == detail
    kept = set(full) - set(DROPPED) - {"controls", "states", "detail"}
    assert {k: data[k] for k in kept} == {k: full[k] for k in kept}
    assert {k: data[k] for k in DROPPED} == DROPPED
    if detail == "plan":
        assert (data["controls"], data["states"]) == (full["controls"], full["states"])
    else:
        assert (data["controls"], data["states"]) == (full["controls"][:1], [])
    SolveReply.model_validate(data)  # a lower level is still a valid SolveReply
    assert len(reply.residuals) == N + 1  # the service's own reply is not touched


def test_first_control_of_a_plan_without_controls_is_empty():
    reply = _reply().model_copy(update={"controls": [], "states": [], "status": "diverged"})
    assert json.loads(encode(reply_at(reply, "first_control")))["controls"] == []


@pytest.mark.parametrize("seq", [0, 7, 123456789])
def test_the_plan_of_a_full_reply_is_its_json_and_seq(seq):
    reply = _reply()
    plan = Plan.model_construct(**reply.__dict__, seq=seq)
    assert plan_json(encode(reply), seq) == encode(plan)
    assert Plan.model_validate_json(plan_json(encode(reply), seq)).seq == seq


def test_detail_is_validated_and_defaults_to_full():
    assert decode(b'{"state": {}}', SolveRequest).detail == "full"
    for d in DETAILS:
        assert decode(json.dumps({"state": {}, "detail": d}).encode(), SolveRequest).detail == d
    with pytest.raises(InputError) as e:
        decode(b'{"state": {}, "detail": "everything"}', SolveRequest)
    assert e.value.path == "detail" and "first_control" in e.value.message
    # a state's answer is the published Plan, always full
    with pytest.raises(InputError) as e:
        decode(b'{"state": {}, "detail": "plan"}', StateUpdate)
    assert e.value.path == "detail"
    with pytest.raises(ValidationError):
        SolveRequest(state={}, detail="first")


def test_the_python_client_sends_detail_only_below_full():
    x0 = {"p": (1, 2, 3)}
    full = json.loads(solve_body(x0, 0.5))
    assert full == {"state": {"p": [1.0, 2.0, 3.0]}, "t": 0.5}  # as before there was a detail
    fast = json.loads(solve_body(x0, 0.5, detail="first_control"))
    assert fast == {**full, "detail": "first_control"}


X0 = {"R": [1, 0, 0, 0], "p": [2.0, -0.0, 1e-320], "v": [0, 1.5e2, 0]}
ACCEPTED = [
    {"state": X0},
    {"state": X0, "t": 12, "detail": "first_control"},
    {"state": X0, "t": 1e9, "obstacles": [{"name": "ball", "position": [0, 2], "radius": 0.5}]},
    {"state": X0, "reference": [X0, X0], "detail": "plan"},
    {"state": {}, "t": 123456789012345678901234567890},  # read as a float either way
]
REFUSED = [
    b"",
    b"[]",
    b"  ",
    b'{"state": {"p": [NaN]}}',
    b'{"state": {"p": [Infinity]}}',
    b'{"state": {"p": [1e999]}}',
    b'{"state": {"p": [' + b"9" * 4400 + b"]}}",
    b'{"state": {"\\ud800": [1]}}',
    b'{"state": {"p": [true]}}',
    b'{"state": {}, "t": "0.5"}',
    b'{"state": {}, "detail": "most"}',
    b'{"state": {}, "extra": 1}',
    b'{"state": {}} trailing',
    b"\xef\xbb\xbf" + b'{"state": {}}',
    b'{"state": {"\xe9": [1]}}',
    b'{"state": {}, "reference": ' + b"[" * 3000 + b"]" * 3000 + b"}",
    b'{"state": {}, "obstacles": [{"name": "a", "position": [0, 0]}, {"name": "a", '
    b'"position": [1, 1]}]}',
]


@pytest.mark.parametrize("body", [json.dumps(b).encode() for b in ACCEPTED] + REFUSED)
def test_the_one_pass_decode_of_a_solve_request_is_the_exact_paths(body):
    from service.server.codec import ONE_PASS, decode_exact, decode_solve

    assert SolveRequest in ONE_PASS

    def outcome(f):
        try:
            return f(body, SolveRequest)
        except InputError as e:
            return (e.code, e.message, e.path)

    one, exact = outcome(decode), outcome(decode_exact)
    assert one == exact == outcome(lambda body, _: decode_solve(body))
    assert isinstance(one, SolveRequest) == (body not in REFUSED)


def test_a_duplicate_key_is_the_last_one_on_both_paths():
    from service.server.codec import decode_exact

    body = b'{"state": {}, "t": 1, "t": 2.5}'
    assert decode(body, SolveRequest).t == decode_exact(body, SolveRequest).t == 2.5


@pytest.mark.parametrize("extra", [{}, {"seq": 3}, {"detail": "plan", "unknown": 1}])
def test_construct_is_model_construct(extra):
    from schemas.messages import construct

    full = _reply().__dict__
    for values in (dict(full, **extra), {k: full[k] for k in reversed(full)} | extra):
        for cls in (SolveReply, Plan):
            a, b = construct(cls, values), cls.model_construct(**values)
            assert type(a) is cls and a == b and a.model_fields_set == b.model_fields_set
            assert encode(a) == encode(b)  # the same JSON, fields in the same order
    missing = {k: v for k, v in full.items() if k != "states"}  # required: model_construct's
    assert construct(SolveReply, missing) == SolveReply.model_construct(**missing)


def test_reply_from_copies_the_solution_and_names_the_instance():
    from service.server.instance import reply_from

    reply = _reply()
    plan = reply_from(reply, "other", cls=Plan, seq=5)
    assert (type(plan), plan.instance, plan.seq, plan.detail) == (Plan, "other", 5, "full")
    assert plan.residuals is reply.residuals  # shared, not copied: nothing is validated
    assert json.loads(encode(plan)) == {**json.loads(encode(reply)), "instance": "other", "seq": 5}


def _float_reply() -> SolveReply:
    """_reply with every number a float where the schema says float, as the solver builds it
    (pydantic writes an int given for a float as 1.0, orjson as 1: the same JSON number)."""
    reply = _reply()
    (obstacle,) = reply.obstacles
    positions = [[float(x) for x in p] for p in obstacle.positions]
    return reply.model_copy(
        update={"obstacles": [obstacle.model_copy(update={"positions": positions})]}
    )


@pytest.mark.parametrize("detail", DETAILS)
def test_encode_reply_is_pydantics_json_of_the_reply_at_its_level(detail):
    from service.server.codec import encode_reply

    reply = _float_reply()
    assert encode_reply(reply, detail) == encode(reply_at(reply, detail))
    odd = reply.model_copy(  # text to escape, a number past 1e16, a NaN cost as the solver's
        update={"message": 'é☃ "q" \\ \n\t', "t": 1e22, "cost": None, "solve_ms": 4.6e-05}
    )
    assert encode_reply(odd, detail) == encode(reply_at(odd, detail))
    assert json.loads(encode_reply(_reply(), detail)) == json.loads(
        encode(reply_at(_reply(), detail))
    )


def test_encode_reply_falls_back_to_pydantic_for_what_orjson_refuses():
    import numpy as np

    from service.server.codec import encode_reply

    reply = _float_reply()
    big = reply.model_copy(update={"iterations": 2**70})  # orjson stops at 64 bits
    assert encode_reply(big, "first_control") == encode(reply_at(big, "first_control"))
    numpy = reply.model_copy(update={"cost": np.float64(1.5), "iterations": np.int64(2)})
    assert json.loads(encode_reply(numpy)) == json.loads(encode(reply))


def test_no_message_in_a_reply_serialises_a_field_its_own_way():
    """encode_reply writes each model's __dict__: sound only while no field of a reply's
    messages has an alias or a serializer (pydantic's JSON would differ from its fields)."""
    from pydantic import BaseModel

    seen: set[type] = set()
    todo: list[type] = [Plan]
    while todo:
        cls = todo.pop()
        if cls in seen:
            continue
        seen.add(cls)
        decorators = cls.__pydantic_decorators__
        assert not decorators.field_serializers and not decorators.model_serializers, cls
        for name, field in cls.model_fields.items():
            assert field.alias in (None, name) and field.serialization_alias in (None, name)
            for arg in typing.get_args(field.annotation) or (field.annotation,):
                for t in (arg, *typing.get_args(arg)):
                    if isinstance(t, type) and issubclass(t, BaseModel):
                        todo.append(t)
    assert {ConstraintReport, ObstaclePrediction} <= seen
