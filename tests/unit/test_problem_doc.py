"""docs/problem.md is generated from the models, current, complete, and its examples validate."""

from __future__ import annotations

import typing

import yaml
from pydantic import BaseModel

from schemas import docgen
from schemas.factors import Factor
from schemas.reference import Reference
from schemas.world import Geofence, Motion


def test_docs_problem_md_is_current() -> None:
    assert docgen.OUT.read_text() == docgen.render(), "run .venv/bin/python -m schemas.docgen"


def test_every_field_of_every_block_is_documented() -> None:
    text = docgen.OUT.read_text()
    for title, model, _, _ in docgen.blocks():
        for name in model.model_fields:
            assert f"| `{name}` |" in text, (title, name)


def _members(union) -> set[type[BaseModel]]:
    inner = typing.get_args(union)[0]
    return set(typing.get_args(inner))


def test_every_union_member_has_a_block() -> None:
    documented = {model for _, model, _, _ in docgen.blocks()}
    for union in (Factor, Reference, Motion, Geofence):
        missing = _members(union) - documented
        assert not missing, missing


def test_each_example_validates_against_its_model() -> None:
    for title, model, example, _ in docgen.blocks():
        if not example:
            continue
        data = yaml.safe_load(example)
        if isinstance(data, dict) and len(data) == 1:
            data = next(iter(data.values()))
        if isinstance(data, list):
            data = data[0]
        if title.endswith(".<name>"):  # a mapping of name -> block
            data = next(iter(data.values()))
        model.model_validate(data)  # raises, naming the field, if the example is wrong


def test_the_reference_states_the_geofence_sign_and_the_waypoint_fields() -> None:
    text = docgen.OUT.read_text()
    assert "normal . p <= offset" in text
    section = text.split("### `reference: waypoints`")[1].split("###")[0]
    assert "| `points` |" in section and "position" in text.split("### `reference.points[]`")[1]
