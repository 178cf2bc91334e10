"""Problem files: the shipped ones validate; broken ones get `FILE: field.path: message` lines."""

from __future__ import annotations

import glob

import pytest
import yaml

from schemas.load import ProblemError, load_problem, parse_problem

SHIPPED = sorted(glob.glob("problems/*.yaml"))


def test_every_shipped_problem_is_present_and_valid() -> None:
    names = {p.split("/")[-1] for p in SHIPPED}
    assert names >= {
        "hover.yaml",
        "circle.yaml",
        "figure_eight.yaml",
        "static_obstacle.yaml",
        "moving_obstacle.yaml",
        "multi_obstacle.yaml",
        "attitude.yaml",
    }
    for path in SHIPPED:
        assert load_problem(path).name


def _broken(edit) -> list[str]:
    data = yaml.safe_load(open("problems/circle.yaml"))
    edit(data)
    with pytest.raises(ProblemError) as e:
        parse_problem(yaml.safe_dump(data), "bad.yaml")
    return e.value.lines


def test_wrong_type_names_the_field_path_without_union_tags() -> None:
    lines = _broken(lambda d: d["factors"][6].__setitem__("alpha", "fast"))
    assert lines == ["factors[6].alpha: Input should be a valid number"]


def test_unknown_key_is_rejected_with_its_path() -> None:
    lines = _broken(lambda d: d["obstacles"][0].__setitem__("colour", "red"))
    assert lines == ["obstacles[0].colour: Extra inputs are not permitted"]


def test_unknown_factor_type_lists_the_allowed_tags() -> None:
    lines = _broken(lambda d: d["factors"].append({"type": "magic"}))
    assert len(lines) == 1 and lines[0].startswith("factors[7]: Input tag 'magic'")


def test_cross_field_rules() -> None:
    assert _broken(lambda d: d["state"].__setitem__("p", "R2"))[0].startswith(
        "state: model quadrotor needs exactly the components"
    )
    assert "initial_state.R: quaternion [w, x, y, z] must have unit norm (got 1.41421)" in _broken(
        lambda d: d["initial_state"].__setitem__("R", [1.0, 1.0, 0.0, 0.0])
    )
    assert _broken(lambda d: d["factors"][6].__setitem__("obstacles", ["nope"])) == [
        "factors[6].obstacles: unknown obstacle 'nope' (known: ball)"
    ]
    assert _broken(lambda d: d["controls"]["omega"].__setitem__("min", [0, 0])) == [
        "controls.omega: min must have 3 elements (dim), got 2"
    ]
    assert _broken(lambda d: d["factors"][4].__setitem__("sigma", [1.0, 1.0])) == [
        "factors[4].sigma: needs 4 sigmas (one per control element)"
    ]


def test_yaml_syntax_error_names_the_line() -> None:
    with pytest.raises(ProblemError) as e:
        parse_problem("name: x\nmodel: {type: quadrotor\nstate: {}\n", "syntax.yaml")
    assert e.value.lines[0].startswith("line 3, column ")
    assert "YAML syntax error" in e.value.lines[0]
