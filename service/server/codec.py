"""Bytes on the wire <-> pydantic messages, and every failure -> an ErrorReply.

Decoding never raises anything but InputError, so a handler turns any bad message into one
`reply_err` without knowing why it was bad.
"""

from __future__ import annotations

import json
import math
import typing
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from schemas.load import ProblemError, field_path
from schemas.messages import ErrorReply
from service.errors import InputError

M = TypeVar("M", bound=BaseModel)

MAX_PAYLOAD = 1 << 20  # 1 MiB: a problem YAML or a long reference override fits easily
ERROR_CODES = frozenset(typing.get_args(ErrorReply.model_fields["code"].annotation))


def parse_json(payload: bytes) -> Any:
    if len(payload) > MAX_PAYLOAD:
        raise InputError("invalid_request", f"payload of {len(payload)} bytes > {MAX_PAYLOAD}")
    if not payload:
        raise InputError("invalid_json", "empty payload: expected a JSON object")
    try:
        text = payload.decode("utf-8")
        return json.loads(text)
    except UnicodeDecodeError as e:
        raise InputError("invalid_json", f"payload is not UTF-8: {e.reason}") from None
    except json.JSONDecodeError as e:
        raise InputError("invalid_json", f"not JSON: {e.msg} at position {e.pos}") from None
    except RecursionError:
        raise InputError("invalid_json", "JSON nested too deeply") from None


def _non_finite_path(node: Any, path: str = "") -> str | None:
    """Path of the first NaN/inf float, else None.

    JSON has neither, but Python's json accepts the NaN/Infinity literals and reads 1e999 as inf;
    naming the field beats pydantic's generic "finite" message.
    """
    stack = [(node, path)]
    while stack:
        value, where = stack.pop()
        if isinstance(value, float) and not math.isfinite(value):
            return where or "<root>"
        if isinstance(value, dict):
            stack.extend((v, f"{where}.{k}" if where else str(k)) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((v, f"{where}[{i}]") for i, v in enumerate(value))
    return None


def decode(payload: bytes, model: type[M]) -> M:
    """Parse and validate one message; InputError(code, message, path) on any failure."""
    data = parse_json(payload)
    bad = _non_finite_path(data)
    if bad is not None:
        raise InputError("non_finite", "values must be finite numbers", bad)
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise validation_error(e, data, model.__name__) from None


def validation_error(err: ValidationError, data: Any, what: str) -> InputError:
    errors = err.errors(include_url=False)
    parts, first_path = [], None
    for e in errors[:10]:
        path = field_path(tuple(e["loc"]), data)
        first_path = first_path or path or None
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(f"{path}: {msg}" if path else msg)
    more = f" (+{len(errors) - 10} more)" if len(errors) > 10 else ""
    return InputError(
        "invalid_request", f"not a valid {what}: " + "; ".join(parts) + more, first_path
    )


def problem_error(err: ProblemError) -> ErrorReply:
    """invalid_problem with every `path: message` line; path is the first line's field."""
    path = None
    for line in err.lines:
        head, sep, _ = line.partition(": ")
        if sep and not head.startswith("line ") and " " not in head:
            path = head
            break
    return ErrorReply(code="invalid_problem", message="\n".join(err.lines), path=path)


def error_reply(exc: BaseException) -> ErrorReply:
    """Any exception -> ErrorReply; unknown exception types are `internal`."""
    if isinstance(exc, InputError):
        code = exc.code if exc.code in ERROR_CODES else "invalid_request"
        return ErrorReply(code=code, message=exc.message, path=exc.path)
    if isinstance(exc, ProblemError):
        return problem_error(exc)
    return ErrorReply(code="internal", message=f"{type(exc).__name__}: {exc}"[:2000])


def encode(msg: BaseModel) -> bytes:
    return msg.model_dump_json().encode()
