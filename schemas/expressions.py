"""The expression language of problem files: parse, shape-check, free names.

Users write dynamics and residuals as strings, e.g. ``"R @ (thrust / m * e3) - g * e3"``. Text is
parsed with ``ast.parse`` and every node is checked against a whitelist; nothing is ever evaluated.
Pure stdlib on purpose: clients import this module to validate files without casadi or numpy.

Shapes: ``()`` scalar, ``(n,)`` vector, ``(r, c)`` matrix. ``(1,)`` is canonicalised to ``()``
everywhere (a dim-1 control is a scalar), so ``u[0]`` on a scalar is fine. A ``[...]`` literal
stacks its elements, scalars and vectors alike (``[p, v]``); a ``[[...], [...]]`` matrix takes
scalars. ``interp(name, x)`` reads a lookup table (a ``Table`` name, the problem's ``tables:``)
at a scalar x. Error columns are 1-based character positions in the expression text.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TypeVar

MAX_LENGTH = 2000
MAX_DEPTH = 32
MAX_NODES = 400  # per row: an expression, or one element of a list literal / YAML list
MAX_TOTAL_NODES = 4000  # all rows of one field together

Shape = tuple[int, ...]
T = TypeVar("T")


class ExpressionError(ValueError):
    """A bad expression; ``col`` is the 1-based column in the expression text, if known."""

    def __init__(self, message: str, col: int | None = None):
        super().__init__(message if col is None else f"{message} (col {col})")
        self.message = message
        self.col = col


def format_shape(s: Shape) -> str:
    """``()``, ``(3,)``, ``(3, 3)``: Python tuple notation, which users know from numpy."""
    return repr(tuple(s))


@dataclass(frozen=True)
class Group:
    """A Lie-group-valued name: SO2, SE2, SO3 or SE3."""

    kind: str


@dataclass(frozen=True)
class Namespace:
    """A name whose members are read as attributes, e.g. ``ref.position``."""

    members: Mapping[str, Shape] = field(default_factory=dict)


@dataclass(frozen=True)
class Table:
    """A lookup table's name (the problem's `tables:`), read only by ``interp(name, x)``:
    ``shape`` is what one lookup gives, ``()`` or ``(n,)``."""

    shape: Shape = ()


Kind = Shape | Group | Namespace | Table

BUILTIN_CONSTANTS: dict[str, Shape] = {"pi": (), "e1": (3,), "e2": (3,), "e3": (3,)}
ELEMENTWISE = frozenset(
    {"sin", "cos", "tan", "asin", "acos", "atan", "exp", "log", "sqrt", "abs", "tanh", "wrap"}
)
FUNCTIONS: dict[str, int] = {f: 1 for f in ELEMENTWISE} | {
    "atan2": 2,
    "min": 2,
    "max": 2,
    "clip": 3,
    "norm": 1,
    "dot": 2,
    "cross": 2,
    "hat": 1,
    "diag": 1,
    "interp": 2,
}
GROUP_ATTRS: dict[str, dict[str, Shape]] = {
    "SO2": {"R": (2, 2), "theta": ()},
    "SE2": {"R": (2, 2), "t": (2,), "x": (), "y": (), "theta": ()},
    "SO3": {"R": (3, 3)},
    "SE3": {"R": (3, 3), "t": (3,)},
}

# ------------------------------------------------------------------------------------------ IR


@dataclass(frozen=True)
class Num:
    value: float
    col: int | None = None


@dataclass(frozen=True)
class Name:
    id: str
    col: int | None = None


@dataclass(frozen=True)
class Attr:
    """``name.attr`` on a group or namespace name; col is the attribute's."""

    value: Name
    attr: str
    col: int | None = None


@dataclass(frozen=True)
class Transpose:
    value: Node
    col: int | None = None


@dataclass(frozen=True)
class Unary:
    op: str
    operand: Node
    col: int | None = None


@dataclass(frozen=True)
class Binary:
    """``op`` in + - * / @ **; for ** the right side is always a Num. col is the operator's."""

    op: str
    left: Node
    right: Node
    col: int | None = None


@dataclass(frozen=True)
class Call:
    func: str
    args: tuple[Node, ...]
    col: int | None = None


@dataclass(frozen=True)
class Idx:
    value: int
    col: int | None = None


@dataclass(frozen=True)
class Slice:
    start: int | None
    stop: int | None
    step: int | None
    col: int | None = None


@dataclass(frozen=True)
class Index:
    value: Node
    items: tuple[Idx | Slice, ...]
    col: int | None = None


@dataclass(frozen=True)
class Lookup:
    """``interp(table, x)``: the table's value at the scalar x (col is the call's)."""

    table: Name
    arg: Node
    col: int | None = None


@dataclass(frozen=True)
class Vector:
    items: tuple[Node, ...]
    col: int | None = None


@dataclass(frozen=True)
class Matrix:
    rows: tuple[tuple[Node, ...], ...]
    col: int | None = None


Node = Num | Name | Attr | Transpose | Unary | Binary | Call | Lookup | Index | Vector | Matrix


def children(node: Node) -> tuple[Node, ...]:
    """Sub-expressions in evaluation order (Attr has none: its name is resolved with it; a
    Lookup only its argument: the table's name is resolved with it)."""
    if isinstance(node, Lookup):
        return (node.arg,)
    if isinstance(node, Transpose | Index):
        return (node.value,)
    if isinstance(node, Unary):
        return (node.operand,)
    if isinstance(node, Binary):
        return (node.left, node.right)
    if isinstance(node, Call):
        return node.args
    if isinstance(node, Vector):
        return node.items
    if isinstance(node, Matrix):
        return tuple(x for row in node.rows for x in row)
    return ()


def fold(
    root: object,
    combine: Callable[[object, list[T]], T],
    kids: Callable[[object], tuple] = children,
) -> T:
    """Post-order ``combine(node, child_results)`` with an explicit stack: no recursion limit."""
    todo: list[tuple[object, int]] = [(root, -1)]
    done: list[T] = []
    while todo:
        node, n = todo.pop()
        if n < 0:
            sub = kids(node)
            todo.append((node, len(sub)))
            todo.extend((k, -1) for k in reversed(sub))
        else:
            args = done[len(done) - n :]
            del done[len(done) - n :]
            done.append(combine(node, args))
    return done[0]


# ------------------------------------------------------------------------------------- parsing

_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.MatMult: "@", ast.Pow: "**"}
_FORBIDDEN = {
    ast.Lambda: "lambda",
    ast.IfExp: "conditional expressions",
    ast.Compare: "comparisons",
    ast.BoolOp: "'and' / 'or'",
    ast.ListComp: "comprehensions",
    ast.SetComp: "comprehensions",
    ast.DictComp: "comprehensions",
    ast.GeneratorExp: "comprehensions",
    ast.JoinedStr: "f-strings",
    ast.Starred: "starred arguments",
    ast.NamedExpr: "':=' assignments",
    ast.Dict: "dicts",
    ast.Set: "sets",
    ast.Tuple: "tuples (write a vector as [a, b])",
    ast.Slice: "slices outside of [...]",
}


def _number(value: object, col: int | None) -> Num:
    if isinstance(value, bool) or not isinstance(value, int | float):
        what = "strings" if isinstance(value, str | bytes) else f"{type(value).__name__} values"
        raise ExpressionError(f"{what} are not allowed; expected a number", col)
    try:
        x = float(value)
    except OverflowError:
        raise ExpressionError("number is too large", col) from None
    if not math.isfinite(x):
        raise ExpressionError("numbers must be finite", col)
    return Num(x, col)


class _Source:
    """Maps ast byte offsets (UTF-8, single line) to 1-based character columns."""

    def __init__(self, text: str, lead: int):
        self.text, self.lead, self.raw = text, lead, text.encode()

    def col(self, byte_offset: int) -> int:
        chars = byte_offset if self.text.isascii() else len(self.raw[:byte_offset].decode())
        return self.lead + chars + 1

    def at(self, node: ast.AST) -> int:
        return self.col(node.col_offset)

    def operator(self, node: ast.BinOp, symbol: str) -> int:
        # the operator sits between the operands (only brackets and spaces around it)
        a = self.col(node.left.end_col_offset or 0) - 1 - self.lead
        b = self.col(node.right.col_offset) - 1 - self.lead
        i = self.text.find(symbol, a, b)
        return self.lead + (i if i >= 0 else a) + 1

    def const_int(self, node: ast.expr) -> int:
        sign, inner = 1, node
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
            sign, inner = (-1 if isinstance(node.op, ast.USub) else 1), node.operand
        if isinstance(inner, ast.Constant) and type(inner.value) is int:
            return sign * inner.value
        raise ExpressionError("indices must be constant integers", self.at(node))

    def index_item(self, node: ast.expr) -> Idx | Slice:
        if isinstance(node, ast.Slice):
            start, stop, step = (
                None if x is None else self.const_int(x)
                for x in (node.lower, node.upper, node.step)
            )
            return Slice(start, stop, step, self.at(node))
        return Idx(self.const_int(node), self.at(node))

    def kids(self, node: object) -> tuple:
        """Validate one ast node and return the ast children to convert."""
        if isinstance(node, ast.Constant | ast.Name):
            return ()
        if isinstance(node, ast.UnaryOp):
            if not isinstance(node.op, ast.USub | ast.UAdd):
                raise ExpressionError("only unary - and + are allowed", self.at(node))
            return (node.operand,)
        if isinstance(node, ast.BinOp):
            if type(node.op) not in _BINOPS:
                sym = type(node.op).__name__
                raise ExpressionError(f"operator {sym} is not allowed", self.at(node))
            return (node.left,) if isinstance(node.op, ast.Pow) else (node.left, node.right)
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name):
                raise ExpressionError("only named functions can be called", self.at(node))
            name, col = node.func.id, self.at(node)
            if name not in FUNCTIONS:
                raise ExpressionError(f"unknown function {name!r}", col)
            if node.keywords:
                raise ExpressionError(f"{name}() takes no keyword arguments", col)
            if len(node.args) != FUNCTIONS[name]:
                n = FUNCTIONS[name]
                got = len(node.args)
                raise ExpressionError(f"{name}() takes {n} argument(s), got {got}", col)
            return tuple(node.args)
        if isinstance(node, ast.Attribute):
            if node.attr.startswith("_"):
                at = self.col(node.end_col_offset or 0) - len(node.attr)
                raise ExpressionError(f"attribute {node.attr!r} is not allowed", at)
            return (node.value,)
        if isinstance(node, ast.Subscript):
            return (node.value,)
        if isinstance(node, ast.List):
            if not node.elts:
                raise ExpressionError("empty vector", self.at(node))
            return tuple(node.elts)
        what = _FORBIDDEN.get(type(node), f"{type(node).__name__} expressions")
        raise ExpressionError(f"not allowed in an expression: {what}", self.at(node))

    def build(self, node: object, args: list[Node]) -> Node:
        col = self.at(node)
        if isinstance(node, ast.Constant):
            return _number(node.value, col)
        if isinstance(node, ast.Name):
            if node.id.startswith("__"):
                raise ExpressionError(f"name {node.id!r} is not allowed", col)
            return Name(node.id, col)
        if isinstance(node, ast.UnaryOp):
            return Unary("-" if isinstance(node.op, ast.USub) else "+", args[0], col)
        if isinstance(node, ast.BinOp):
            sym = _BINOPS[type(node.op)]
            if sym == "**":
                args = [args[0], self.exponent(node.right)]
            return Binary(sym, args[0], args[1], self.operator(node, sym))
        if isinstance(node, ast.Call):
            if node.func.id == "interp":
                if not isinstance(args[0], Name):
                    msg = "interp() takes a table's name first, e.g. interp(curvature, s)"
                    raise ExpressionError(msg, args[0].col or col)
                return Lookup(args[0], args[1], col)
            return Call(node.func.id, tuple(args), col)
        if isinstance(node, ast.Attribute):
            at = self.col(node.end_col_offset or 0) - len(node.attr)
            if node.attr == "T":
                return Transpose(args[0], at)
            if not isinstance(args[0], Name):
                raise ExpressionError(f"attribute .{node.attr} only works on a name", at)
            return Attr(args[0], node.attr, at)
        if isinstance(node, ast.Subscript):
            sl = node.slice
            items = sl.elts if isinstance(sl, ast.Tuple) else [sl]
            if len(items) > 2:
                raise ExpressionError("at most two indices are allowed", self.at(sl))
            return Index(args[0], tuple(self.index_item(x) for x in items), col)
        assert isinstance(node, ast.List)
        return _literal(args, [isinstance(e, ast.List) for e in node.elts], col)

    def exponent(self, node: ast.expr) -> Num:
        inner, sign = node, 1.0
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
            inner, sign = node.operand, (-1.0 if isinstance(node.op, ast.USub) else 1.0)
        ok = isinstance(inner, ast.Constant) and type(inner.value) in (int, float)
        if not ok or not abs(inner.value) <= 16:
            msg = "the exponent of ** must be a constant number of magnitude at most 16"
            raise ExpressionError(msg, self.at(node))
        return Num(sign * float(inner.value), self.at(node))


def _literal(items: list[Node], nested: list[bool], col: int | None) -> Vector | Matrix:
    """``[a, b]`` is a vector; a list of lists is a matrix (each inner list one row)."""
    if not any(nested):
        return Vector(tuple(items), col)
    if not all(nested):
        raise ExpressionError("a matrix literal needs every row written as [...]", col)
    rows = tuple(r.items for r in items)
    if len({len(r) for r in rows}) != 1:
        raise ExpressionError("matrix rows have different lengths", col)
    return Matrix(rows, col)


def _count(node: Node) -> int:
    return fold(node, lambda _n, kids: 1 + sum(kids))


def _check_nodes(body: ast.expr) -> None:
    """The node limit holds per row (each element of a top-level [...] literal) and the rows
    together are bounded by MAX_TOTAL_NODES: a model of many rows needs no slicing tricks."""
    rows = body.elts if isinstance(body, ast.List) else [body]
    total = 1 if isinstance(body, ast.List) else 0
    for i, row in enumerate(rows):
        n = sum(isinstance(x, ast.expr) for x in ast.walk(row))
        if n > MAX_NODES:
            where = "expression" if len(rows) == 1 and row is body else f"row {i}"
            raise ExpressionError(f"{where} has {n} nodes; at most {MAX_NODES}")
        total += n
    if total > MAX_TOTAL_NODES:
        raise ExpressionError(f"expression has {total} nodes; at most {MAX_TOTAL_NODES} in all")


def _parse_text(source: str) -> Node:
    if len(source) > MAX_LENGTH:
        raise ExpressionError(f"expression is {len(source)} characters; at most {MAX_LENGTH}")
    if not source.isascii():
        # Python folds identifiers to NFKC (`ｐｉ` would silently mean `pi`): what a reviewer
        # reads in the YAML must be what compiles, so only ASCII gets that far
        i, ch = next((i, c) for i, c in enumerate(source) if not c.isascii())
        raise ExpressionError(f"non-ASCII character {ch!r} (U+{ord(ch):04X}); use ASCII", i + 1)
    if "#" in source:
        raise ExpressionError("comments are not allowed", source.index("#") + 1)
    # YAML block scalars keep newlines; as spaces they keep columns and need no continuation
    text = source.replace("\r", " ").replace("\n", " ").replace("\t", " ")
    depth = 0
    for i, ch in enumerate(text):  # bound nesting before the parser's C stack sees it
        if ch in "([{":
            depth += 1
            if depth > MAX_DEPTH:
                raise ExpressionError(f"brackets nest deeper than {MAX_DEPTH}", i + 1)
        elif ch in ")]}":
            depth -= 1
    body = text.lstrip(" ")
    lead = len(text) - len(body)
    try:
        tree = ast.parse(body, mode="eval")
    except SyntaxError as e:
        col = lead + e.offset if e.offset and e.offset > 0 else None
        raise ExpressionError(f"not a valid expression: {e.msg}", col) from None
    except Exception as e:  # ValueError (int digits), RecursionError, MemoryError, ...
        raise ExpressionError(f"not a valid expression: {str(e)[:200]}") from None
    _check_nodes(tree.body)
    src = _Source(body, lead)
    return fold(tree.body, src.build, src.kids)


def parse(source: str | int | float | list) -> Node:
    """A YAML value as an expression: a string, a number, or a (nested) list of those.

    Columns of list elements written as strings refer to that element's own text.
    """
    if isinstance(source, str):
        return _parse_text(source)
    if isinstance(source, list):
        if not source:
            raise ExpressionError("empty vector")
        if len(source) > MAX_NODES:
            raise ExpressionError(f"list has {len(source)} elements; at most {MAX_NODES}")
        nested = [isinstance(x, list) for x in source]
        items: list[Node] = []
        for x in source:  # a row is one level down; deeper lists fail the "scalar" check there
            if isinstance(x, list) and any(isinstance(y, list) for y in x):
                raise ExpressionError("lists nest at most two levels (a matrix)")
            items.append(parse(x))
        out = _literal(items, nested, None)  # each item had the per-row limit in _parse_text
        if _count(out) > MAX_TOTAL_NODES:
            raise ExpressionError(f"expression has more than {MAX_TOTAL_NODES} nodes in all")
        return out
    return _number(source, None)


# -------------------------------------------------------------------------------------- shapes


def _canon(s: Shape) -> Shape:
    return () if tuple(s) == (1,) else tuple(s)


def _lookup(name: str, env: Mapping[str, Kind], col: int | None) -> Kind:
    if name in env:
        kind = env[name]
        return _canon(kind) if isinstance(kind, tuple) else kind
    if name in BUILTIN_CONSTANTS:
        return BUILTIN_CONSTANTS[name]
    raise ExpressionError(f"unknown name {name!r}", col)


def _broadcast(a: Shape, b: Shape, verb: str, col: int | None) -> Shape:
    if a == b or b == ():
        return a
    if a == ():
        return b
    raise ExpressionError(f"cannot {verb} {format_shape(a)} and {format_shape(b)}", col)


def _matmul(a: Shape, b: Shape, col: int | None) -> Shape:
    la, lb = a or (1,), b or (1,)
    if la[-1] == lb[0]:
        return _canon(la[:-1] + lb[1:])  # (r,c)@(c,k), (r,c)@(c,), (n,)@(n,k), (n,)@(n,)
    raise ExpressionError(f"cannot apply @ to {format_shape(a)} and {format_shape(b)}", col)


def _resolve(item: Idx | Slice, n: int, shape: Shape) -> int | list[int]:
    if isinstance(item, Idx):
        if not -n <= item.value < n:
            msg = f"index {item.value} out of range for {format_shape(shape)}"
            raise ExpressionError(msg, item.col)
        return item.value % n
    if item.step == 0:
        raise ExpressionError("slice step cannot be zero", item.col)
    picked = list(range(n)[item.start : item.stop : item.step])
    if not picked:
        raise ExpressionError(f"empty slice of {format_shape(shape)}", item.col)
    return picked


def index_plan(node: Index, shape: Shape) -> tuple[list[int], list[int], Shape]:
    """Rows and columns picked by ``node`` from a value of ``shape``, and the result shape."""
    if len(shape) <= 1:
        if len(node.items) != 1:
            raise ExpressionError(f"too many indices for {format_shape(shape)}", node.col)
        r = _resolve(node.items[0], shape[0] if shape else 1, shape)
        return ([r], [0], ()) if isinstance(r, int) else (r, [0], _canon((len(r),)))
    rows = _resolve(node.items[0], shape[0], shape)
    cols = (
        _resolve(node.items[1], shape[1], shape) if len(node.items) == 2 else list(range(shape[1]))
    )
    out = tuple(len(x) for x in (rows, cols) if isinstance(x, list))
    rows, cols = ([x] if isinstance(x, int) else x for x in (rows, cols))
    return rows, cols, _canon(out)


def _kind_attr(node: Attr, env: Mapping[str, Kind]) -> Shape:
    name = node.value.id
    kind = _lookup(name, env, node.value.col)
    if isinstance(kind, Group):
        attrs = GROUP_ATTRS[kind.kind]
        if node.attr in attrs:
            return attrs[node.attr]
        options = ", ".join(f"{name}.{a}" for a in attrs)
        msg = f"{name!r} ({kind.kind}) has no attribute {node.attr!r}; use {options}"
        raise ExpressionError(msg, node.col)
    if isinstance(kind, Namespace):
        if node.attr in kind.members:
            return _canon(kind.members[node.attr])
        options = ", ".join(sorted(kind.members))
        raise ExpressionError(f"{name!r} has no member {node.attr!r}; members: {options}", node.col)
    raise ExpressionError(f"{name!r} has no attribute {node.attr!r}", node.col)


def _call_shape(node: Call, a: list[Shape]) -> Shape:
    f, col = node.func, node.col
    if f in ELEMENTWISE:
        return a[0]
    if f in ("atan2", "min", "max"):
        return _broadcast(a[0], a[1], f"apply {f} to", col)
    if f == "clip":
        return _broadcast(_broadcast(a[0], a[1], "clip", col), a[2], "clip", col)
    vec = [len(s) <= 1 for s in a]
    if f == "norm" and vec[0]:
        return ()
    if f == "dot" and all(vec) and (a[0] or (1,)) == (a[1] or (1,)):
        return ()
    if f == "cross" and a[0] == a[1] and a[0] in ((3,), (2,)):
        return (3,) if a[0] == (3,) else ()
    if f == "hat" and a[0] in ((3,), ()):
        return (3, 3) if a[0] else (2, 2)
    if f == "diag" and vec[0]:
        n = a[0][0] if a[0] else 1
        return (n, n)
    if f == "diag" and a[0][0] == a[0][1]:
        return _canon(a[0][:1])
    got = ", ".join(format_shape(s) for s in a)
    need = {
        "norm": "a vector",
        "dot": "two vectors of the same length",
        "cross": "two 3-vectors or two 2-vectors",
        "hat": "a 3-vector or a scalar",
        "diag": "a vector or a square matrix",
    }[f]
    raise ExpressionError(f"{f}() needs {need}, got {got}", col)


_VERBS = {"+": "add", "-": "subtract", "*": "multiply", "/": "divide"}


def infer_node(node: Node, kids: list[Shape], env: Mapping[str, Kind]) -> Shape:
    """Shape of one node from its children's shapes (the step ``infer`` folds)."""
    if isinstance(node, Num):
        return ()
    if isinstance(node, Name):
        kind = _lookup(node.id, env, node.col)
        if isinstance(kind, Group):
            if kind.kind in ("SO2", "SO3"):
                return () if kind.kind == "SO2" else (3, 3)
            n = node.id
            msg = f"{n!r} is an {kind.kind} pose; use {n}.R, {n}.t"
            msg += f", {n}.x, {n}.y or {n}.theta" if kind.kind == "SE2" else ""
            raise ExpressionError(msg, node.col)
        if isinstance(kind, Namespace):
            options = ", ".join(f"{node.id}.{m}" for m in sorted(kind.members))
            raise ExpressionError(f"{node.id!r} is a namespace; use {options}", node.col)
        if isinstance(kind, Table):
            msg = f"{node.id!r} is a lookup table; read it as interp({node.id}, x)"
            raise ExpressionError(msg, node.col)
        return kind
    if isinstance(node, Attr):
        return _kind_attr(node, env)
    if isinstance(node, Transpose):
        return kids[0][::-1] if len(kids[0]) == 2 else kids[0]
    if isinstance(node, Unary):
        return kids[0]
    if isinstance(node, Binary):
        if node.op == "@":
            return _matmul(kids[0], kids[1], node.col)
        if node.op == "**":
            return kids[0]
        return _broadcast(kids[0], kids[1], _VERBS[node.op], node.col)
    if isinstance(node, Call):
        return _call_shape(node, kids)
    if isinstance(node, Lookup):
        return _lookup_shape(node, kids[0], env)
    if isinstance(node, Index):
        return index_plan(node, kids[0])[2]
    if isinstance(node, Vector):
        return _canon((sum(_stacked_rows(kids, node.items)),))
    for s, x in zip(kids, children(node), strict=True):
        if s != ():
            msg = f"elements of a [[...]] matrix literal must be scalars, got {format_shape(s)}"
            raise ExpressionError(msg, x.col)
    return (len(node.rows), len(node.rows[0]))


def _stacked_rows(shapes: list[Shape], items: tuple[Node, ...]) -> list[int]:
    """Rows each element of a vector literal contributes: a scalar 1, an (n,) vector n (the
    literal stacks them, so ``[p, v]`` of two 3-vectors is a 6-vector)."""
    out = []
    for s, x in zip(shapes, items, strict=True):
        if len(s) > 1:
            msg = f"elements of a [...] literal must be scalars or vectors, got {format_shape(s)}"
            raise ExpressionError(msg, x.col)
        out.append(s[0] if s else 1)
    return out


def _lookup_shape(node: Lookup, arg: Shape, env: Mapping[str, Kind]) -> Shape:
    name = node.table.id
    kind = _lookup(name, env, node.table.col)
    if not isinstance(kind, Table):
        raise ExpressionError(f"{name!r} is not a lookup table (the problem's tables:)", node.col)
    if arg != ():
        raise ExpressionError(f"interp() looks up a scalar, got {format_shape(arg)}", node.col)
    return _canon(kind.shape)


def infer(node: Node, env: Mapping[str, Kind]) -> Shape:
    """Shape of ``node``; names come from ``env``, then pi, e1, e2, e3. (1,) comes back ()."""
    return fold(node, lambda n, kids: infer_node(n, kids, env))


def check(node: Node, env: Mapping[str, Kind], expected: Shape) -> Shape:
    """``infer``, then require ``expected`` (``()`` and ``(1,)`` are the same)."""
    got = infer(node, env)
    if got != _canon(expected):
        raise ExpressionError(f"shape {format_shape(got)} where {format_shape(expected)} is needed")
    return got


def free_names(node: Node) -> set[str]:
    """Names the expression reads (``ref`` for ``ref.position``; pi/e1..e3 included if used)."""

    def names(n: object, kids: list[set[str]]) -> set[str]:
        out = set().union(*kids)
        if isinstance(n, Name):
            out.add(n.id)
        elif isinstance(n, Attr | Lookup):
            out.add(n.value.id if isinstance(n, Attr) else n.table.id)
        return out

    return fold(node, names)
