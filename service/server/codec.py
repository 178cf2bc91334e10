"""Bytes on the wire <-> pydantic messages, and every failure -> an ErrorReply.

Decoding never raises anything but InputError, so a handler turns any bad message into one
`reply_err` without knowing why it was bad. Inbound messages are validated in strict mode: a
string or a bool is not a number (`"t": "0.5"`, `"p": [true, 0, 1]`), an integer is a float.
"""

from __future__ import annotations

import json
import math
import typing
from typing import Any, TypeVar

import orjson
from pydantic import BaseModel, ValidationError

from schemas.load import ProblemError, error_line, field_path
from schemas.messages import ErrorReply, SolveReply, SolveRequest, construct
from service.errors import InputError

M = TypeVar("M", bound=BaseModel)

MAX_PAYLOAD = 1 << 20  # 1 MiB: a problem YAML or a long reference override fits easily
ERROR_CODES = frozenset(typing.get_args(ErrorReply.model_fields["code"].annotation))
SURROGATE = "a lone UTF-16 surrogate is not text"


def _parse_int(text: str) -> int | float:
    # Python refuses int() of more than 4,300 digits (a ValueError json would raise as is); an
    # integer that long is no valid field's value, and as a float (inf) the finiteness check
    # names its field. 18 digits keep every int64 exact.
    return int(text) if len(text) <= 18 else float(text)


def parse_json(payload: bytes) -> Any:
    if len(payload) > MAX_PAYLOAD:
        raise InputError("invalid_request", f"payload of {len(payload)} bytes > {MAX_PAYLOAD}")
    if not payload:
        raise InputError("invalid_json", "empty payload: expected a JSON object")
    try:
        text = payload.decode("utf-8")
        return json.loads(text, parse_int=_parse_int)
    except UnicodeDecodeError as e:
        raise InputError("invalid_json", f"payload is not UTF-8: {e.reason}") from None
    except json.JSONDecodeError as e:
        raise InputError("invalid_json", f"not JSON: {e.msg} at position {e.pos}") from None
    except RecursionError:
        raise InputError("invalid_json", "JSON nested too deeply") from None


def printable(text: str) -> str:
    """Text that encodes as UTF-8: a lone surrogate (JSON's "\\ud800") becomes its escape."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _encodable(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def bad_value(node: Any) -> InputError | None:
    """The first NaN/inf number or lone-surrogate string (key or value), else None.

    JSON has no NaN/inf, but Python's json accepts the NaN/Infinity literals and reads 1e999 as
    inf; naming the field beats pydantic's generic "finite" message. A lone surrogate is valid
    JSON syntax but no Unicode text: it cannot be echoed in a reply (Zenoh would drop a reply
    that fails to encode, and the client would see only a timeout), so it is refused here,
    before any handler quotes it. Iterative: nesting depth cannot overflow the interpreter.
    """
    stack: list[tuple[Any, str]] = [(node, "")]
    while stack:
        value, where = stack.pop()
        if isinstance(value, float) and not math.isfinite(value):
            return InputError("non_finite", "values must be finite numbers", where or "<root>")
        if isinstance(value, str) and not _encodable(value):
            return InputError("invalid_request", SURROGATE, printable(where) or "<root>")
        if isinstance(value, dict):
            for k, v in value.items():
                path = f"{where}.{k}" if where else str(k)
                if not _encodable(k):
                    return InputError("invalid_request", f"key: {SURROGATE}", printable(path))
                stack.append((v, path))
        elif isinstance(value, list):
            stack.extend((v, f"{where}[{i}]") for i, v in enumerate(value))
    return None


# Models whose JSON validation in one pass (pydantic-core parses and validates) accepts exactly
# what the path of decode_exact does, NaN/inf and lone surrogates refused alike: no field where
# strict JSON and strict Python validation differ (tuples, integers: the path below reads an
# integer of over 18 digits as a float). A solve query is decoded at the solver's rate.
ONE_PASS: frozenset[type[BaseModel]] = frozenset({SolveRequest})


def decode(payload: bytes, model: type[M]) -> M:
    """Parse and validate one message; InputError(code, message, path) on any failure.

    A ONE_PASS model without a backslash in its JSON (no escape, so no surrogate to find) is
    tried in one pass first; whatever that refuses goes the exact path, which names why.
    """
    if model in ONE_PASS and 0 < len(payload) <= MAX_PAYLOAD and b"\\" not in payload:
        try:  # model_validate_json less its Python wrapper
            return model.__pydantic_validator__.validate_json(payload, strict=True)
        except ValidationError:
            pass
    return decode_exact(payload, model)


_VALIDATE_SOLVE = SolveRequest.__pydantic_validator__.validate_json


def decode_solve(payload: bytes) -> SolveRequest:
    """decode(payload, SolveRequest) in fewer Python steps, the solve path's (each one costs
    several times its hot-loop figure on the cache a solve leaves)."""
    if b"\\" not in payload and len(payload) <= MAX_PAYLOAD:
        try:
            return _VALIDATE_SOLVE(payload, strict=True)
        except ValidationError:
            pass
    return decode_exact(payload, SolveRequest)


def decode_exact(payload: bytes, model: type[M]) -> M:
    """decode's path for any message: JSON, then bad_value, then strict validation."""
    data = parse_json(payload)
    bad = bad_value(data)
    if bad is not None:
        raise bad
    try:
        return model.model_validate(data, strict=True)
    except ValidationError as e:
        raise validation_error(e, data, model.__name__) from None


def validation_error(err: ValidationError, data: Any, what: str) -> InputError:
    errors = err.errors(include_url=False)
    parts, first_path = [], None
    for e in errors[:10]:
        path = field_path(tuple(e["loc"]), data)
        first_path = first_path or path or None
        parts.append(error_line(e, data))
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
    """Any exception -> ErrorReply; unknown exception types are `internal`.

    Every text is made UTF-8-safe: an error that quotes bad input must still encode.
    """
    if isinstance(exc, InputError):
        code = exc.code if exc.code in ERROR_CODES else "invalid_request"
        reply = ErrorReply(code=code, message=exc.message, path=exc.path)
    elif isinstance(exc, ProblemError):
        reply = problem_error(exc)
    else:
        reply = ErrorReply(code="internal", message=f"{type(exc).__name__}: {exc}"[:2000])
    path = None if reply.path is None else printable(reply.path)
    return reply.model_copy(update={"message": printable(reply.message), "path": path})


def encode(msg: BaseModel) -> bytes:
    return msg.model_dump_json().encode()


# what each lower detail level leaves empty (SolveRequest.detail documents the levels)
_PLAN_EMPTY = {"reference": [], "obstacles": [], "residuals": {}, "constraints": []}
_FIRST_CONTROL_EMPTY = {**_PLAN_EMPTY, "states": []}


def reply_at(reply: SolveReply, detail: str) -> SolveReply:
    """The reply a client asked for: `reply` itself at full, else a copy with what the level
    drops left empty. Constructed, not validated: every value is the service's own."""
    if detail == "full":
        return reply
    return construct(SolveReply, _fields_at(reply, detail))


def _fields_at(reply: SolveReply, detail: str) -> dict[str, Any]:
    """reply's fields at a lower level, in their order (a merge keeps each key's place)."""
    if detail == "first_control":
        dropped = {**_FIRST_CONTROL_EMPTY, "controls": reply.controls[:1]}
    else:
        dropped = _PLAN_EMPTY
    return {**reply.__dict__, **dropped, "detail": detail}


def _plain(value: Any) -> Any:
    """What orjson cannot encode by itself: a nested message (its fields, in order) or a numpy
    scalar; anything else is not the service's own value (encode_reply falls back)."""
    if isinstance(value, BaseModel):
        return value.__dict__
    item = getattr(value, "item", None)  # a numpy scalar
    if item is not None:
        return item()
    raise TypeError(f"{type(value).__name__} is no JSON value")


def encode_reply(reply: SolveReply, detail: str = "full") -> bytes:
    """encode(reply_at(reply, detail)) in one call of orjson over the fields the service built:
    the same JSON (tests/unit/test_reply_detail.py) in under half pydantic's time on the cold
    cache a solve leaves (circle.yaml, right after a solve: first_control 0.015 ms against
    0.037 for reply_at and encode, full 0.054 against 0.116). Sound while no message in a
    reply renames or serialises a field its own way (the test checks); a value orjson refuses
    (an integer past 64 bits, no JSON type) goes pydantic's way."""
    fields = reply.__dict__ if detail == "full" else _fields_at(reply, detail)
    try:
        return orjson.dumps(fields, default=_plain)
    except (TypeError, ValueError):  # orjson.JSONEncodeError is a TypeError
        return encode(construct(SolveReply, fields))


def plan_json(full_reply: bytes, seq: int) -> bytes:
    """The Plan of a full SolveReply's JSON without encoding it again: a Plan is the reply and
    its seq, its last field (tests/unit/test_reply_detail.py holds this to encode(Plan))."""
    if not full_reply.endswith(b"}"):
        raise ValueError("not a JSON object")
    return b'%s,"seq":%d}' % (full_reply[:-1], seq)
