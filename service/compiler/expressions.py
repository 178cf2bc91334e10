"""Lower a checked expression (schemas.expressions) to a CasADi SX expression.

Scalars are 1x1, vectors n x 1 columns, matrices r x c. Shapes are re-inferred alongside the
values, so a transpose or an index knows whether an n x 1 value is a vector or a matrix.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from schemas.expressions import (
    Attr,
    Binary,
    Call,
    Group,
    Index,
    Kind,
    Lookup,
    Matrix,
    Name,
    Namespace,
    Node,
    Num,
    Shape,
    Table,
    Transpose,
    Unary,
    Vector,
    fold,
    index_plan,
    infer_node,
)


@dataclass
class GroupValue:
    """A symbolic group element: R is 2x2 or 3x3, t a 2x1/3x1 column, theta 1x1 (SO2/SE2)."""

    kind: str
    R: ca.SX
    t: ca.SX | None = None
    theta: ca.SX | None = None

    def angle(self) -> ca.SX:
        return self.theta if self.theta is not None else ca.atan2(self.R[1, 0], self.R[0, 0])


@dataclass
class TableValue:
    """A lookup table as CasADi: an interpolant over a sorted grid [lo, hi] giving `shape`."""

    fn: ca.Function
    lo: float
    hi: float
    shape: Shape

    def __call__(self, x: ca.SX) -> ca.SX:
        # held at its end values outside the grid: CasADi's bspline is 0 there and its linear
        # table extrapolates, neither what a track or a map means past its last knot
        return self.fn(ca.fmin(ca.fmax(x, self.lo), self.hi))


def table(name: str, method: str, x: list[float], values: list) -> TableValue:
    """The interpolant of one `tables:` entry (validated by the schema: x strictly increasing,
    values one list per output or one list of numbers, each as long as x)."""
    rows = values if values and isinstance(values[0], list) else [values]
    data = np.asarray(rows, dtype=float)  # outputs x knots
    # CasADi's interpolant takes the outputs of each knot together (column-major over outputs)
    fn = ca.interpolant(f"table_{name}", method, [list(map(float, x))], data.T.ravel().tolist())
    shape = (len(rows),) if len(rows) > 1 else ()
    return TableValue(fn, float(x[0]), float(x[-1]), shape)


Value = ca.SX | GroupValue | TableValue | Mapping[str, ca.SX]

_UNARY = {
    "sin": ca.sin,
    "cos": ca.cos,
    "tan": ca.tan,
    "asin": ca.asin,
    "acos": ca.acos,
    "atan": ca.atan,
    "exp": ca.exp,
    "log": ca.log,
    "sqrt": ca.sqrt,
    "abs": ca.fabs,
    "tanh": ca.tanh,
    "wrap": lambda a: ca.atan2(ca.sin(a), ca.cos(a)),  # (-pi, pi], smooth away from the cut
}
_BINARY = {
    "+": lambda a, b: a + b,
    "-": lambda a, b: a - b,
    "*": lambda a, b: a * b,  # SX * is elementwise
    "/": lambda a, b: a / b,
}
_UNIT = {"e1": [1.0, 0.0, 0.0], "e2": [0.0, 1.0, 0.0], "e3": [0.0, 0.0, 1.0]}


def _sx(value: object) -> ca.SX:
    return value if isinstance(value, ca.SX) else ca.SX(ca.DM(value))


def _shape(x: ca.SX) -> Shape:
    r, c = x.shape
    return () if (r, c) == (1, 1) else (r,) if c == 1 else (r, c)


def _kind(value: object) -> Kind:
    if isinstance(value, GroupValue):
        return Group(value.kind)
    if isinstance(value, TableValue):
        return Table(value.shape)
    if isinstance(value, Mapping):
        return Namespace({k: _shape(_sx(v)) for k, v in value.items()})
    return _shape(_sx(value))


def _hat(w: ca.SX, shape: Shape) -> ca.SX:
    if shape == (3,):
        return ca.skew(w)
    return ca.vertcat(ca.horzcat(0, -w), ca.horzcat(w, 0))


def _call(f: str, a: list[ca.SX], s: list[Shape]) -> ca.SX:
    if f in _UNARY:
        return _UNARY[f](a[0])
    if f == "atan2":
        return ca.atan2(a[0], a[1])
    if f in ("min", "max"):
        return (ca.fmin if f == "min" else ca.fmax)(a[0], a[1])
    if f == "clip":
        return ca.fmin(ca.fmax(a[0], a[1]), a[2])
    if f == "norm":
        return ca.norm_2(a[0])
    if f == "dot":
        return ca.dot(a[0], a[1])
    if f == "cross":
        return ca.cross(a[0], a[1]) if s[0] == (3,) else a[0][0] * a[1][1] - a[0][1] * a[1][0]
    if f == "hat":
        return _hat(a[0], s[0])
    assert f == "diag"
    return ca.diag(a[0])


def _matmul(a: ca.SX, b: ca.SX, sa: Shape, sb: Shape) -> ca.SX:
    if len(sa) < 2 and len(sb) < 2:
        return ca.dot(a, b)
    if len(sa) < 2:  # (n,) @ (n, k) -> (k,) as a column
        return ca.mtimes(a.T, b).T
    return ca.mtimes(a, b)


def _attr(node: Attr, value: Value) -> ca.SX:
    if isinstance(value, GroupValue):
        if node.attr == "R":
            return value.R
        if node.attr == "theta":
            return value.angle()
        if value.t is None:
            raise ValueError(f"{node.value.id!r}: GroupValue of kind {value.kind} has no t")
        return {"t": value.t, "x": value.t[0], "y": value.t[1]}[node.attr]
    return _sx(value[node.attr])  # a namespace; infer has checked the member exists


def _name(node: Name, env: Mapping[str, Value]) -> ca.SX:
    if node.id not in env:  # a built-in constant (infer rejected anything else)
        return ca.SX(math.pi) if node.id == "pi" else ca.SX(ca.DM(_UNIT[node.id]))
    value = env[node.id]
    if isinstance(value, GroupValue):  # bare SO2 is its angle, bare SO3 its matrix
        return value.angle() if value.kind == "SO2" else value.R
    return _sx(value)


def _lower_node(node: Node, a: list[ca.SX], s: list[Shape], env: Mapping[str, Value]) -> ca.SX:
    if isinstance(node, Num):
        return ca.SX(node.value)
    if isinstance(node, Name):
        return _name(node, env)
    if isinstance(node, Attr):
        return _attr(node, env[node.value.id])
    if isinstance(node, Transpose):
        return a[0].T if len(s[0]) == 2 else a[0]
    if isinstance(node, Unary):
        return -a[0] if node.op == "-" else a[0]
    if isinstance(node, Binary):
        if node.op == "@":
            return _matmul(a[0], a[1], s[0], s[1])
        if node.op == "**":
            return ca.constpow(a[0], a[1])
        return _BINARY[node.op](a[0], a[1])
    if isinstance(node, Call):
        return _call(node.func, a, s)
    if isinstance(node, Lookup):
        return ca.reshape(env[node.table.id](a[0]), -1, 1)
    if isinstance(node, Index):
        rows, cols, out = index_plan(node, s[0])
        sub = a[0][rows, cols]
        return sub if len(out) == 2 else ca.reshape(sub, sub.numel(), 1)  # a row -> a column
    if isinstance(node, Vector):
        return ca.vertcat(*a)  # scalars and (n,) columns alike: the literal stacks them
    assert isinstance(node, Matrix)
    c = len(node.rows[0])
    return ca.vertcat(*(ca.horzcat(*a[i : i + c]) for i in range(0, len(a), c)))


def lower(node: Node, env: Mapping[str, Value]) -> ca.SX:
    """CasADi SX of ``node``; raises ExpressionError exactly where ``infer`` would."""
    kinds = {name: _kind(value) for name, value in env.items()}

    def step(n: object, kids: list[tuple[ca.SX, Shape]]) -> tuple[ca.SX, Shape]:
        values, shapes = [k[0] for k in kids], [k[1] for k in kids]
        shape = infer_node(n, shapes, kinds)  # raises on bad shapes before casadi sees them
        return _lower_node(n, values, shapes, env), shape

    return fold(node, step)[0]
