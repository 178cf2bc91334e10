"""schemas/json/*.schema.json are current with the pydantic models and well formed."""

from __future__ import annotations

import argparse
import json

from schemas import export
from schemas.messages import ErrorReply, SolveRequest
from service.commands import schema as schema_cmd


def test_checked_in_schemas_are_current():
    stale = export.stale()
    assert not stale, f"stale JSON Schema files {stale}: run `graphmpc schema` and commit them"


def test_every_model_has_a_file():
    names = {p.name for p in export.JSON_DIR.glob("*.schema.json")}
    assert names == set(export.expected())
    assert {"problem.schema.json", "solve_request.schema.json", "error_reply.schema.json"} <= names


def test_files_are_json_schema():
    for path in export.JSON_DIR.glob("*.schema.json"):
        doc = json.loads(path.read_text())
        assert doc["$schema"].endswith("2020-12/schema"), path
        assert doc["type"] == "object" and doc["title"], path
        assert doc.get("additionalProperties") is False, f"{path}: unknown keys must be errors"


def test_inbound_defaults_are_optional_outbound_fields_required():
    request = json.loads((export.JSON_DIR / "solve_request.schema.json").read_text())
    assert request["required"] == ["state"]  # t, obstacles, reference have defaults
    error = json.loads((export.JSON_DIR / "error_reply.schema.json").read_text())
    assert set(error["required"]) == {"code", "message", "path"}  # always sent
    sample = ErrorReply(code="busy", message="m").model_dump(mode="json")
    assert set(sample) == set(error["properties"])
    assert set(SolveRequest.model_fields) == set(request["properties"])


def test_cli_check_and_write(tmp_path, capsys):
    args = argparse.Namespace(check=True, dir=str(tmp_path))
    assert schema_cmd.main(args) == 1  # empty folder: everything missing
    assert schema_cmd.main(argparse.Namespace(check=False, dir=str(tmp_path))) == 0
    assert schema_cmd.main(args) == 0
    victim = tmp_path / "plan.schema.json"
    victim.write_text(victim.read_text().replace('"Plan"', '"Old"'))
    (tmp_path / "gone.schema.json").write_text("{}")
    assert schema_cmd.main(args) == 1
    err = capsys.readouterr().err
    assert "plan.schema.json" in err and "gone.schema.json" in err
    assert schema_cmd.main(argparse.Namespace(check=False, dir=str(tmp_path))) == 0
    assert not (tmp_path / "gone.schema.json").exists()
    assert schema_cmd.main(args) == 0
