"""Read a problem file; every failure becomes `FILE: path.to.field: what was expected`.

A file is parsed with YAML's safe loader (no tags that build objects) and validated strictly:
a number must be written as a number (`mass: "1"` and `mass: true` are errors; an integer where
a float is expected is fine), and every number is finite and within ±MAX_MAGNITUDE
(schemas/common.py). Nesting deeper than MAX_DEPTH and alias expansions beyond MAX_NODES are
refused before validation, so neither recursion nor a "billion laughs" file can take down the
reader.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from schemas.common import OUT_OF_RANGE
from schemas.problem import Problem

# far deeper than any problem file (an expression list is 3 levels below a factor, 5 from the top)
MAX_DEPTH = 64
# nodes after expanding aliases: a 1 MiB file of plain YAML has far fewer
MAX_NODES = 2_000_000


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
        if part in ("function-after", "function-before", "function-wrap", "[key]"):
            continue  # [key]: the error is the mapping key's, which the path already names
        out += f".{part}" if out else str(part)
        node = node.get(part) if isinstance(node, dict) else None
    return out


def validation_lines(err: ValidationError, data: Any) -> list[str]:
    return [error_line(e, data) for e in err.errors(include_url=False)]


def error_line(e: Any, data: Any) -> str:
    """One pydantic error as `path: message`; an out-of-range number's path is completed with
    the field below the model that found it (its message starts with that field)."""
    path = field_path(tuple(e["loc"]), data)
    msg = e["msg"].removeprefix("Value error, ")
    if e["type"] == OUT_OF_RANGE:
        below = e["ctx"]["field"]
        msg = msg.removeprefix(f"{below}: ")
        path = f"{path}.{below}" if path and not below.startswith("[") else f"{path}{below}"
    return f"{path}: {msg}" if path else msg


class _TooDeep(yaml.YAMLError):
    def __init__(self, mark: Any):
        self.mark = mark


class _Loader(yaml.SafeLoader):
    """The safe loader that counts nesting while composing (the composer recurses per level)."""

    def __init__(self, stream: str):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _TooDeep(self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def _construct_int(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> Any:
    # Python refuses int() of more than 4,300 digits (ValueError); such a number is out of
    # range anyway, and inf lets the range check name its field
    try:
        return yaml.SafeLoader.construct_yaml_int(loader, node)
    except ValueError as e:
        if "digits" not in str(e):
            raise
        return -math.inf if node.value.lstrip().startswith("-") else math.inf


_Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)
# YAML 1.1 (PyYAML) reads `1e-3` and `1.0e3` as strings: a float needs a dot and a signed
# exponent. Strict validation would then refuse `sigma: 1e-3`, so an exponent makes a float, as
# in YAML 1.2 and JSON (an integer without one stays an integer).
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
    list("-+.0123456789"),
)


class RecursiveAliasError(Exception):
    """A YAML node that contains itself (`a: &a [*a]`)."""


def expanded_size(data: Any, cap: int = MAX_NODES) -> int:
    """Nodes of the tree with every alias expanded (memoised per shared object: linear time),
    counting stopped past cap.

    RecursiveAliasError for a node that contains itself (YAML allows `a: &a [*a]`).
    """
    sizes: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[Any, bool]] = [(data, False)]
    while stack:
        node, children_done = stack.pop()
        if not isinstance(node, dict | list):
            continue
        kids = list(node.values()) if isinstance(node, dict) else node
        if children_done:
            open_nodes.discard(id(node))
            total = 1 + sum(sizes.get(id(k), 1) for k in kids)
            sizes[id(node)] = min(total, cap + 1)
            continue
        if id(node) in open_nodes:
            raise RecursiveAliasError
        if id(node) in sizes:
            continue
        open_nodes.add(id(node))
        stack.append((node, True))
        stack.extend((k, False) for k in kids)
    return sizes.get(id(data), 1)


def parse_problem(text: str, source: str = "<problem>") -> Problem:
    """Parse YAML text into a Problem, or raise ProblemError naming line or field."""
    try:
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except _TooDeep as e:
        where = f"line {e.mark.line + 1}, column {e.mark.column + 1}: " if e.mark else ""
        raise ProblemError(source, [f"{where}nested deeper than {MAX_DEPTH} levels"]) from None
    except RecursionError:  # MAX_DEPTH makes this unreachable; belt and braces
        raise ProblemError(source, ["nested too deeply"]) from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ProblemError(source, [f"{where}YAML syntax error: {e.problem or e}"]) from None
    except yaml.YAMLError as e:
        raise ProblemError(source, [f"YAML syntax error: {e}"]) from None
    except (ValueError, TypeError, AttributeError, OverflowError) as e:
        # a scalar its tag cannot build: `!!int x`, a date `2001-13-45`, `!!timestamp x`
        raise ProblemError(source, [f"YAML value that cannot be read: {e}"]) from None
    if not isinstance(data, dict):
        raise ProblemError(source, ["the file must hold a mapping (name: ..., model: ..., ...)"])
    try:
        size = expanded_size(data)
    except RecursiveAliasError:
        raise ProblemError(source, ["an alias refers to a node that contains it"]) from None
    if size > MAX_NODES:
        raise ProblemError(source, [f"more than {MAX_NODES} values once aliases are expanded"])
    try:
        return Problem.model_validate(data, strict=True)
    except ValidationError as e:
        raise ProblemError(source, validation_lines(e, data)) from None


def load_problem(path: str | Path) -> Problem:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ProblemError(str(path), [f"cannot read: {e.strerror}"]) from None
    return parse_problem(text, str(path))
