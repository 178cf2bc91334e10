"""JSON Schema of the problem file and every wire message, exported to schemas/json/.

The pydantic models are the source of truth; the exported files let a client in any language
validate or generate types without Python. `graphmpc schema --check` (and a test) fails when a
file is stale, so the checked-in schemas never drift from the models.

Messages the service receives are exported in pydantic's validation mode (defaulted fields are
optional for the sender); messages it sends in serialization mode (every field is present).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from pydantic import BaseModel
from pydantic.json_schema import GenerateJsonSchema

from schemas import messages
from schemas.problem import Problem

JSON_DIR = Path(__file__).parent / "json"

# What the service receives (validation mode) and what it sends (serialization mode).
INBOUND: tuple[type[BaseModel], ...] = (
    Problem,
    messages.SolveRequest,
    messages.StateUpdate,
    messages.ObstacleUpdate,
    messages.ObstacleUpdates,
    messages.ProblemSwap,
)
OUTBOUND: tuple[type[BaseModel], ...] = (
    messages.Solution,
    messages.SolveReply,
    messages.Plan,
    messages.ErrorReply,
    messages.ProblemInfo,
    messages.NeighbourReport,
    messages.Setpoint,
    messages.Status,
)


def file_name(model: type[BaseModel]) -> str:
    """SolveRequest -> solve_request.schema.json."""
    snake = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", model.__name__).lower()
    return f"{snake}.schema.json"


class _SentSchema(GenerateJsonSchema):
    """Serialization mode where a defaulted field is still required: the service always sends
    every field (as pydantic's json_schema_serialization_defaults_required, without touching the
    models' config)."""

    def field_is_required(self, field, total: bool) -> bool:  # type: ignore[override]
        if self.mode == "serialization":
            return not field.get("serialization_exclude")
        return super().field_is_required(field, total)


def render(model: type[BaseModel], mode: str) -> str:
    schema = model.model_json_schema(mode=mode, schema_generator=_SentSchema)
    head = {"$schema": "https://json-schema.org/draft/2020-12/schema"}
    return json.dumps(head | schema, indent=2, sort_keys=False, ensure_ascii=False) + "\n"


def expected() -> dict[str, str]:
    out = {file_name(m): render(m, "validation") for m in INBOUND}
    out |= {file_name(m): render(m, "serialization") for m in OUTBOUND}
    return out


def stale(directory: Path = JSON_DIR) -> list[str]:
    """Files that differ from the models, are missing, or are left over from a removed model."""
    want = expected()
    bad = [n for n, text in want.items() if _read(directory / n) != text]
    extra = [p.name for p in directory.glob("*.schema.json") if p.name not in want]
    return sorted(bad + extra)


def write(directory: Path = JSON_DIR) -> list[str]:
    """Rewrite what is stale, delete leftovers; returns the names touched."""
    directory.mkdir(parents=True, exist_ok=True)
    want = expected()
    touched = []
    for name, text in want.items():
        if _read(directory / name) != text:
            (directory / name).write_text(text)
            touched.append(name)
    for p in directory.glob("*.schema.json"):
        if p.name not in want:
            p.unlink()
            touched.append(p.name)
    return sorted(touched)


def _read(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None
