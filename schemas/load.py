"""Read a problem file; every failure becomes `FILE: path.to.field: what was expected`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from schemas.problem import Problem


class ProblemError(Exception):
    """A problem file that does not parse or validate; `lines` holds one message per error."""

    def __init__(self, source: str, lines: list[str]):
        self.source = source
        self.lines = lines
        super().__init__("\n".join(f"{source}: {line}" for line in lines))


def field_path(loc: tuple[Any, ...], data: Any) -> str:
    """`('factors', 4, 'vcbf', 'alpha')` -> `factors[4].alpha`.

    pydantic puts the tag of a discriminated union into `loc`; it is dropped where the input at
    that point is a mapping whose `type` is that tag, so the path names fields the user wrote
    (`reference: {type: waypoints, waypoints: [...]}` gives `reference.points: Field required`
    and `reference.waypoints: Extra inputs are not permitted`).
    """
    out = ""
    node = data
    tag_dropped = False
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            node = node[part] if isinstance(node, list) and 0 <= part < len(node) else None
            tag_dropped = False
            continue
        # the union's tag comes right after the field holding the mapping, once (a field may
        # have the tag's name too: `reference: {type: waypoints, waypoints: ...}`)
        if isinstance(node, dict) and node.get("type") == part and not tag_dropped:
            tag_dropped = True
            continue
        tag_dropped = False
        if part in ("function-after", "function-before", "function-wrap"):
            continue
        out += f".{part}" if out else str(part)
        node = node.get(part) if isinstance(node, dict) else None
    return out


def validation_lines(err: ValidationError, data: Any) -> list[str]:
    lines = []
    for e in err.errors(include_url=False):
        path = field_path(tuple(e["loc"]), data)
        msg = e["msg"].removeprefix("Value error, ")
        lines.append(f"{path}: {msg}" if path else msg)
    return lines


def parse_problem(text: str, source: str = "<problem>") -> Problem:
    """Parse YAML text into a Problem, or raise ProblemError naming line or field."""
    try:
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ProblemError(source, [f"{where}YAML syntax error: {e.problem or e}"]) from None
    except yaml.YAMLError as e:
        raise ProblemError(source, [f"YAML syntax error: {e}"]) from None
    if not isinstance(data, dict):
        raise ProblemError(source, ["the file must hold a mapping (name: ..., model: ..., ...)"])
    try:
        return Problem.model_validate(data)
    except ValidationError as e:
        raise ProblemError(source, validation_lines(e, data)) from None


def load_problem(path: str | Path) -> Problem:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ProblemError(str(path), [f"cannot read: {e.strerror}"]) from None
    return parse_problem(text, str(path))
