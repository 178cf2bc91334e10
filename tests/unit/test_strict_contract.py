"""Issue 11's hostile inputs at the contract: every number finite and in range, strict wire
types, huge integers, lone surrogates and deep nesting refused with an error naming the field.

The payloads are the issue's own (items 3, 5 and 6); tests/system/test_hostile.py sends the same
through a live service.
"""

from __future__ import annotations

import json
import math

import pytest
import yaml

from schemas.common import MAX_MAGNITUDE, first_bad_number
from schemas.load import MAX_DEPTH, ProblemError, parse_problem
from schemas.messages import ObstacleUpdates, SolveRequest, StateUpdate
from service.errors import InputError
from service.server.codec import decode, encode, error_reply

CIRCLE = open("problems/circle.yaml").read()
X0 = {"R": [1.0, 0.0, 0.0, 0.0], "p": [0.0, 0.0, 1.0], "v": [0.0, 0.0, 0.0]}
INF, NAN = math.inf, math.nan


def _problem_lines(edit) -> list[str]:
    data = yaml.safe_load(CIRCLE)
    edit(data)
    with pytest.raises(ProblemError) as e:
        parse_problem(yaml.safe_dump(data), "bad.yaml")
    return e.value.lines


def _set(*path_value):
    *path, value = path_value

    def edit(d):
        node = d
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value

    return edit


def _box(d):
    d["geofence"] = {"type": "box", "min": [-5, -5, 0], "max": [5, INF, 3]}
    d["factors"].append({"type": "geofence", "alpha": 1.0, "sigma": 0.1})


def _plane(d):
    d["geofence"] = {"type": "halfspaces", "planes": [{"normal": [0, 0, 1], "offset": NAN}]}
    d["factors"].append({"type": "geofence", "alpha": 1.0, "sigma": 0.1})


VCBF = 6  # circle.yaml's factors[6]
# (edit, the field the error must name): item 5 of the issue, one by one
NON_FINITE_SWAPS = [
    (_set("model", "mass", INF), "model.mass"),
    (_set("obstacles", 0, "radius", INF), "obstacles[0].radius"),
    (_set("obstacles", 0, "radius", 1e300), "obstacles[0].radius"),
    (_set("reference", "radius", INF), "reference.radius"),
    (_set("reference", "height", NAN), "reference.height"),
    (_set("reference", "center", [NAN, NAN]), "reference.center[0]"),
    (_set("reference", "yaw", NAN), "reference.yaw"),
    (_set("reference", "speed", 1e308), "reference.speed"),
    (_set("factors", VCBF, "sigma", INF), f"factors[{VCBF}].sigma"),
    (_set("factors", VCBF, "alpha", INF), f"factors[{VCBF}].alpha"),
    (_set("factors", VCBF, "margin", INF), f"factors[{VCBF}].margin"),
    (_set("solver", "initial_sigma", INF), "solver.initial_sigma"),
    (_set("solver", "deadline_ms", INF), "solver.deadline_ms"),
    (_box, "geofence.max[1]"),
    (_plane, "geofence.planes[0].offset"),
    (_set("obstacles", 0, "velocity", [0, -INF, 0]), "obstacles[0].velocity[1]"),
    (_set("controls", "thrust", "max", [1e10]), "controls.thrust.max[0]"),
    (_set("initial_state", "p", [0, 0, NAN]), "initial_state.p[2]"),
]


def test_circle_has_a_vcbf_where_the_table_says() -> None:
    assert yaml.safe_load(CIRCLE)["factors"][VCBF]["type"] == "vcbf"


@pytest.mark.parametrize(("edit", "field"), NON_FINITE_SWAPS)
def test_non_finite_or_huge_number_in_a_problem_names_its_field(edit, field: str) -> None:
    lines = _problem_lines(edit)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{field}: "), lines
    assert "finite" in lines[0] or f"±{MAX_MAGNITUDE:g}" in lines[0], lines


def test_the_yaml_spellings_of_inf_and_nan_are_refused() -> None:
    for text in (".inf", "-.inf", ".nan", ".NaN", "1e999"):
        with pytest.raises(ProblemError) as e:
            parse_problem(CIRCLE.replace("mass: 1.0", f"mass: {text}"), "bad.yaml")
        assert e.value.lines[0].startswith("model.mass: "), (text, e.value.lines)


def test_the_limit_itself_and_yaml_ints_for_floats_are_accepted() -> None:
    p = parse_problem(CIRCLE.replace("mass: 1.0", "mass: 2"), "ok.yaml")
    assert p.model.mass == 2.0 and isinstance(p.model.mass, float)
    data = yaml.safe_load(CIRCLE)
    data["obstacles"][0]["center"] = [MAX_MAGNITUDE, 0.0, 1.0]
    assert parse_problem(yaml.safe_dump(data)).obstacles[0].center[0] == MAX_MAGNITUDE


def test_strings_and_booleans_are_not_numbers_in_a_problem() -> None:
    for text in ('"1.0"', "true", "'2'"):
        with pytest.raises(ProblemError) as e:
            parse_problem(CIRCLE.replace("mass: 1.0", f"mass: {text}"), "bad.yaml")
        assert e.value.lines == ["model.mass: Input should be a valid number"], text


def test_a_4400_digit_integer_in_a_problem_is_out_of_range_not_a_crash() -> None:
    with pytest.raises(ProblemError) as e:
        parse_problem(CIRCLE.replace("mass: 1.0", "mass: " + "1" * 4400), "bad.yaml")
    assert e.value.lines[0].startswith("model.mass: "), e.value.lines


@pytest.mark.parametrize("depth", [MAX_DEPTH + 1, 1000, 5000])
def test_deep_yaml_is_an_invalid_problem_not_a_recursion_error(depth: int) -> None:
    flow = CIRCLE + "\ndescription2: " + "[" * depth + "]" * depth + "\n"
    block = CIRCLE + "\nextra:\n" + "".join("  " * i + "a:\n" for i in range(1, depth))
    for text in (flow, block):
        with pytest.raises(ProblemError) as e:
            parse_problem(text, "deep.yaml")
        assert e.value.lines[0].endswith(f"nested deeper than {MAX_DEPTH} levels"), e.value.lines
        reply = error_reply(e.value)
        assert reply.code == "invalid_problem"


def test_an_alias_bomb_is_refused_before_it_is_expanded() -> None:
    letters = "abcdefghij"
    text = "a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"{b}: &{b} [" + ", ".join([f"*{a}"] * 10) + "]\n"
        for a, b in zip(letters, letters[1:], strict=False)
    )  # 10**10 values once expanded
    with pytest.raises(ProblemError) as e:
        parse_problem(text, "bomb.yaml")
    assert "aliases are expanded" in e.value.lines[0]


def test_first_bad_number_walks_deep_input_without_recursion() -> None:
    deep: list = [1e300]
    for _ in range(20_000):
        deep = [deep]
    path, value = first_bad_number({"x": deep})
    assert path.startswith("x[0][0]") and value == 1e300
    assert first_bad_number({"ok": [1, 2.5, True, "1e999", None]}) is None


# -------------------------------------------------------------------------------- wire


def _wire_error(payload: bytes | dict, model=SolveRequest) -> InputError:
    if isinstance(payload, dict):
        payload = json.dumps(payload).encode()
    with pytest.raises(InputError) as e:
        decode(payload, model)
    encode(error_reply(e.value))  # the reply must be sendable
    return e.value


@pytest.mark.parametrize(
    ("body", "path"),
    [
        ({"state": X0, "t": "0.5"}, "t"),
        ({"state": X0, "t": True}, "t"),
        ({"state": {**X0, "p": ["2", "0", "1"]}}, "state.p[0]"),
        ({"state": {**X0, "p": [True, 0, 1]}}, "state.p[0]"),
        ({"state": X0, "obstacles": [{"name": "ball", "position": ["0", 2, 1]}]}, None),
    ],
)
def test_strict_types_on_the_wire(body: dict, path: str | None) -> None:
    err = _wire_error(body)
    assert err.code == "invalid_request"
    assert path is None or err.path == path, err
    assert "valid number" in err.message


def test_ints_are_floats_on_the_wire() -> None:
    req = decode(json.dumps({"state": {**X0, "p": [2, 0, 1]}, "t": 1}).encode(), SolveRequest)
    assert req.state["p"] == [2.0, 0.0, 1.0] and req.t == 1.0


def test_a_4400_digit_integer_in_state_is_non_finite_with_its_path() -> None:
    payload = b'{"state": {"R": [1, 0, 0, 0], "p": [' + b"1" * 4400 + b', 0, 1], "v": [0, 0, 0]}}'
    err = _wire_error(payload)
    assert (err.code, err.path) == ("non_finite", "state.p[0]")
    big_seq = b'{"state": {"R": [1, 0, 0, 0], "p": [0, 0, 1], "v": [0, 0, 0]}, "seq": ' + (
        b"9" * 4400 + b"}"
    )
    assert _wire_error(big_seq, StateUpdate).path == "seq"


@pytest.mark.parametrize("model", [SolveRequest, StateUpdate])
def test_a_lone_surrogate_key_is_refused_with_a_reply_that_encodes(model) -> None:
    payload = b'{"state": {"R": [1, 0, 0, 0], "p": [0, 0, 1], "v": [0, 0, 0], "\\ud800": [1]}}'
    err = _wire_error(payload, model)
    assert err.code == "invalid_request"
    assert err.path == "state.\\ud800"  # the surrogate as its escape: printable, encodable
    reply = json.loads(encode(error_reply(err)))
    assert reply["path"] == "state.\\ud800" and "surrogate" in reply["message"]


def test_a_lone_surrogate_value_is_refused() -> None:
    payload = b'{"obstacles": [{"name": "\\udfff", "position": [0, 0, 1]}]}'
    err = _wire_error(payload, ObstacleUpdates)
    assert (err.code, err.path) == ("invalid_request", "obstacles[0].name")
    ok_pair = b'{"obstacles": [{"name": "\\ud83d\\ude00", "position": [0, 0, 1]}]}'
    assert decode(ok_pair, ObstacleUpdates).obstacles[0].name == "\U0001f600"


def test_an_error_quoting_a_surrogate_still_encodes() -> None:
    reply = error_reply(InputError("unknown_obstacle", "unknown obstacle '\ud800'", "x.\udc00"))
    assert json.loads(encode(reply))["message"] == "unknown obstacle '\\ud800'"
    assert json.loads(encode(error_reply(RuntimeError("\ud800"))))["code"] == "internal"


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_wire_numbers_name_their_field(literal: str) -> None:
    payload = b'{"state": {"R": [1, 0, 0, 0], "p": [0, 0, 1], "v": [0, 0, 0]}, "t": '
    err = _wire_error(payload + literal.encode() + b"}")
    assert (err.code, err.path) == ("non_finite", "t")


def test_obstacle_updates_obey_the_problem_files_range() -> None:
    for field, value in (
        ("radius", 1e300),
        ("position", [0, 1e300, 1]),
        ("velocity", [1e12, 0, 0]),
    ):
        body = {"name": "ball", "position": [0, 2, 1], field: value}
        err = _wire_error({"obstacles": [body]}, ObstacleUpdates)
        assert err.code == "invalid_request" and err.path == f"obstacles[0].{field}", err
        assert f"±{MAX_MAGNITUDE:g}" in err.message


def test_deep_json_is_invalid_json() -> None:
    assert _wire_error(b"[" * 100_000).code == "invalid_json"
    assert _wire_error(b'{"state": ' * 5000 + b"{}" + b"}" * 5000).code == "invalid_json"


@pytest.mark.parametrize(
    "value", ["2001-13-45", "!!int x", "!!float x", "!!timestamp x", "0x" + "f" * 4000]
)
def test_a_yaml_scalar_its_tag_cannot_build_is_an_invalid_problem(value: str) -> None:
    with pytest.raises(ProblemError) as e:
        parse_problem(CIRCLE.replace("mass: 1.0", f"mass: {value}"), "bad.yaml")
    assert len(e.value.lines) == 1 and e.value.lines[0], e.value.lines
    assert error_reply(e.value).code == "invalid_problem"


def test_a_4400_digit_integer_as_a_name_is_an_invalid_problem() -> None:
    # found by the fuzz: `name: 111…` (4,400 digits) once came back `internal`
    text = CIRCLE.replace("name: circle", "name: " + "1" * 4400)
    with pytest.raises(ProblemError) as e:
        parse_problem(text, "bad.yaml")
    assert e.value.lines[0].startswith("name: "), e.value.lines


def test_exponent_notation_is_a_number_in_a_problem() -> None:
    # PyYAML (YAML 1.1) reads `1e-3` as a string, which strict validation would refuse
    p = parse_problem(CIRCLE.replace("mass: 1.0", "mass: 12e-1"), "ok.yaml")
    assert p.model.mass == pytest.approx(1.2)
    with pytest.raises(ProblemError) as e:
        parse_problem(CIRCLE.replace("radius: 0.3", "radius: 1e300"), "bad.yaml")
    assert e.value.lines == [
        "obstacles[0].radius: 1e+300 is beyond ±1e+09 (the limit on every number)"
    ]
