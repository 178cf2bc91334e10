"""The YAML expression language: whitelist parsing, shape checking, CasADi lowering, fuzzing."""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.expressions import (
    MAX_DEPTH,
    MAX_LENGTH,
    MAX_NODES,
    ExpressionError,
    Group,
    Matrix,
    Namespace,
    Num,
    Vector,
    check,
    format_shape,
    free_names,
    infer,
    parse,
)
from service.compiler.expressions import GroupValue, lower

QUAD = "R @ (thrust / m * e3 - diag(D) @ R.T @ v / m) - g * e3"
QUAD_ENV = {"R": Group("SO3"), "v": (3,), "thrust": (), "m": (), "g": (), "D": (3,)}
ENV = {
    "v": (3,),
    "w": (3,),
    "p": (2,),
    "s": (),
    "u": (1,),
    "M": (3, 4),
    "A": (3, 3),
    "X": Group("SE2"),
    "Q": Group("SO2"),
    "P": Group("SE3"),
    "R": Group("SO3"),
    "ref": Namespace({"position": (3,), "velocity": (3,), "yaw": ()}),
}


def shape(text: str | int | float | list, env: dict | None = None) -> tuple[int, ...]:
    return infer(parse(text), ENV if env is None else env)


def error(text: str | int | float | list, env: dict | None = None) -> ExpressionError:
    with pytest.raises(ExpressionError) as e:
        shape(text, env)
    return e.value


# ---------------------------------------------------------------------------------- happy paths


def test_quadrotor_dynamics_is_a_3_vector() -> None:
    node = parse(QUAD)
    assert infer(node, QUAD_ENV) == (3,)
    assert check(node, QUAD_ENV, (3,)) == (3,)
    assert free_names(node) == {"R", "thrust", "m", "e3", "D", "v", "g"}


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1", ()),
        ("-s + +2.5", ()),
        ("v * s - w / 2", (3,)),
        ("v ** 2 + s ** -1.5", (3,)),
        ("A @ v", (3,)),
        ("v @ w", ()),
        ("v @ M", (4,)),
        ("A @ M", (3, 4)),
        ("M.T", (4, 3)),
        ("v.T", (3,)),
        ("[s, 1, 2]", (3,)),
        ("[[1, 2], [s, 4]]", (2, 2)),
        ("v[2]", ()),
        ("v[-1]", ()),
        ("v[0:2]", (2,)),
        ("v[::-1]", (3,)),
        ("v[1:2]", ()),
        ("M[1, 2]", ()),
        ("M[:, 0]", (3,)),
        ("M[0]", (4,)),
        ("M[0:2]", (2, 4)),
        ("M[1, 1:3]", (2,)),
        ("M[0:2, 1:3]", (2, 2)),
        ("u[0] + u", ()),
        ("u * v", (3,)),
        ("sin(v) + cos(s) + tan(v) + asin(s) + acos(s) + atan(v)", (3,)),
        ("exp(v) + log(v) + sqrt(v) + abs(v) + tanh(v) + wrap(v)", (3,)),
        ("atan2(v, s) + min(v, w) + max(s, v) + clip(v, -1, 1)", (3,)),
        ("norm(v) + dot(v, w) + cross(p, p)", ()),
        ("cross(v, w)", (3,)),
        ("hat(v)", (3, 3)),
        ("hat(s)", (2, 2)),
        ("diag(v)", (3, 3)),
        ("diag(A)", (3,)),
        ("pi * e1 + e2 - e3", (3,)),
        ("X.R @ p + X.t + [X.x, X.y] * X.theta", (2,)),
        ("Q + Q.theta", ()),
        ("Q.R", (2, 2)),
        ("P.R @ P.t", (3,)),
        ("R @ v + R.R.T @ w", (3,)),
        ("ref.position - v + ref.yaw", (3,)),
        ("ref.position[0:2].T", (2,)),
        ("(v +\n  w)", (3,)),
        ("  v", (3,)),
        (2, ()),
        (-1.5, ()),
        (["s", 1, "v[0] * 2"], (3,)),
        ([[1, 0], [0, "s"]], (2, 2)),
    ],
)
def test_shapes(text: str | int | float | list, expected: tuple[int, ...]) -> None:
    assert shape(text) == expected


def test_ir_of_yaml_values_and_literals() -> None:
    assert parse(3) == Num(3.0)
    assert isinstance(parse([1, 2]), Vector)
    assert isinstance(parse("[[1, 2], [3, 4]]"), Matrix)
    assert parse("v + 1") == parse("v + 1")  # frozen dataclasses compare by value


def test_check_and_names() -> None:
    with pytest.raises(ExpressionError) as e:
        check(parse("v"), ENV, (2,))
    assert str(e.value) == "shape (3,) where (2,) is needed"
    assert check(parse("u"), ENV, (1,)) == ()  # (1,) and () are the same
    assert check(parse("s"), ENV, (1,)) == ()
    assert free_names(parse("ref.position + X.t[0] * sin(s) + pi")) == {"ref", "X", "s", "pi"}
    assert format_shape(()) == "()" and format_shape((3,)) == "(3,)"
    assert format_shape((3, 3)) == "(3, 3)"


def test_builtin_constants_can_be_shadowed() -> None:
    assert shape("e1", {"e1": (2,)}) == (2,)
    assert shape("pi", {"pi": (3,)}) == (3,)


# ------------------------------------------------------------------------------- shape errors


@pytest.mark.parametrize(
    ("text", "message", "col"),
    [
        ("v + thrst", "unknown name 'thrst'", 5),
        ("v + p", "cannot add (3,) and (2,)", 3),
        ("s * v - p", "cannot subtract (3,) and (2,)", 7),
        ("v[3]", "index 3 out of range for (3,)", 3),
        ("v[-4]", "index -4 out of range for (3,)", 3),
        ("M[0, 4]", "index 4 out of range for (3, 4)", 6),
        ("v[5:]", "empty slice of (3,)", 3),
        ("v[::0]", "slice step cannot be zero", 3),
        ("v[0, 1]", "too many indices for (3,)", 1),
        ("A @ p", "cannot apply @ to (3, 3) and (2,)", 3),
        ("X", "'X' is an SE2 pose; use X.R, X.t, X.x, X.y or X.theta", 1),
        ("P + 1", "'P' is an SE3 pose; use P.R, P.t", 1),
        ("ref", "'ref' is a namespace; use ref.position, ref.velocity, ref.yaw", 1),
        ("ref.pos", "'ref' has no member 'pos'; members: position, velocity, yaw", 5),
        ("P.theta", "'P' (SE3) has no attribute 'theta'; use P.R, P.t", 3),
        ("v.x", "'v' has no attribute 'x'", 3),
        ("norm(A)", "norm() needs a vector, got (3, 3)", 1),
        ("dot(v, p)", "dot() needs two vectors of the same length, got (3,), (2,)", 1),
        ("cross(v, p)", "cross() needs two 3-vectors or two 2-vectors, got (3,), (2,)", 1),
        ("hat(p)", "hat() needs a 3-vector or a scalar, got (2,)", 1),
        ("diag(M)", "diag() needs a vector or a square matrix, got (3, 4)", 1),
        ("[A, s]", "elements of a [...] literal must be scalars or vectors, got (3, 3)", 2),
        ("[[v, s]]", "elements of a [[...]] matrix literal must be scalars, got (3,)", 3),
        ("atan2(v, p)", "cannot apply atan2 to (3,) and (2,)", 1),
    ],
)
def test_shape_errors_name_the_column(text: str, message: str, col: int) -> None:
    e = error(text)
    assert (e.message, e.col) == (message, col)
    assert str(e) == f"{message} (col {col})"


# ------------------------------------------------------------------------------ hostile inputs

HOSTILE = [
    "__import__('os')",
    "().__class__",
    "x.__dict__",
    "v.__class__.__bases__",
    "lambda: 1",
    "[x for x in y]",
    "{x for x in y}",
    "(x for x in y)",
    "'a'",
    "b'a'",
    "f'{v}'",
    "10**10**10",
    "v ** s",
    "v ** 17",
    "v ** -16.5",
    "x if y else z",
    "a < b",
    "v == v",
    "a and b",
    "not s",
    "~s",
    "s // 2",
    "s % 2",
    "s << 1",
    "open('f')",
    "eval('1')",
    "sin(x=1)",
    "sin(*v)",
    "sin(1, 2)",
    "clip(v, 1)",
    "(x)(1)",
    "v(1)",
    "sin(v)(1)",
    "(s := 1)",
    "*v",
    "1e999",
    "-1e999",
    "1j",
    "True",
    "None",
    "...",
    "{1: 2}",
    "{1}",
    "(1, 2)",
    "v[s]",
    "v[0.5]",
    "v[True]",
    "v[1:s]",
    "M[0, 1, 2]",
    "X.R.foo",
    "X._private",
    "__builtins__",
    "[]",
    "[[1, 2], 3]",
    "[[1, 2], [3]]",
    "1 +",
    "(1",
    "1)",
    "a\x00b",
    "v # comment",
    "import os",
    "yield 1",
    "await x",
    "s if s else s",
    "",
    "   ",
    "(" * 10000 + "1" + ")" * 10000,
    "(" * (MAX_DEPTH + 1) + "1" + ")" * (MAX_DEPTH + 1),
    "[" * 100 + "]" * 100,
    "1" * 4400,
    "v" * 3000,
    "+".join(["s"] * 250),
    "-" * 1999 + "1",
]


@pytest.mark.parametrize("text", HOSTILE, ids=lambda t: repr(t[:30]))
def test_hostile_text_is_an_expression_error(text: str) -> None:
    error(text)


@pytest.mark.parametrize(
    "value",
    [True, None, {"a": 1}, float("nan"), float("inf"), 10**4400, [], [[[1]]], [[1], 2]],
    ids=lambda v: type(v).__name__,  # str() of a 4400-digit int is itself an error
)
def test_hostile_yaml_values_are_expression_errors(value: object) -> None:
    error(value)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("text", "message", "col"),
    [
        ("__import__('os')", "unknown function '__import__'", 1),
        ("().__class__", "attribute '__class__' is not allowed", 4),
        ("x.__dict__", "attribute '__dict__' is not allowed", 3),
        ("lambda: 1", "not allowed in an expression: lambda", 1),
        ("v + [x for x in y]", "not allowed in an expression: comprehensions", 5),
        ("v + 'a'", "strings are not allowed; expected a number", 5),
        (
            "10**10**10",
            "the exponent of ** must be a constant number of magnitude at most 16",
            5,
        ),
        ("s + (x if y else z)", "not allowed in an expression: conditional expressions", 6),
        ("s + (a < b)", "not allowed in an expression: comparisons", 6),
        ("open('f')", "unknown function 'open'", 1),
        ("2 * sin(x=1)", "sin() takes no keyword arguments", 5),
        ("sin(1, 2)", "sin() takes 1 argument(s), got 2", 1),
        ("s + 1e999", "numbers must be finite", 5),
        ("v[s]", "indices must be constant integers", 3),
        ("1 + __x", "name '__x' is not allowed", 5),
        ("(" * 40 + "1" + ")" * 40, f"brackets nest deeper than {MAX_DEPTH}", MAX_DEPTH + 1),
        ("v # c", "comments are not allowed", 3),
    ],
)
def test_hostile_messages(text: str, message: str, col: int) -> None:
    e = error(text)
    assert (e.message, e.col) == (message, col)


def test_size_limits_are_checked_before_parsing() -> None:
    assert error("v" * 3000).message == f"expression is 3000 characters; at most {MAX_LENGTH}"
    assert error("(" * 10000 + "1" + ")" * 10000).message.startswith("expression is 20001")
    deep = "(" * 999 + "1" + ")" * 999  # within MAX_LENGTH, stopped by the bracket count
    assert error(deep).message == f"brackets nest deeper than {MAX_DEPTH}"
    assert error("+".join(["s"] * 250)).message == f"expression has 499 nodes; at most {MAX_NODES}"
    assert error(10**4400).message == "number is too large"
    assert error("1" * 1999).message == "number is too large"
    assert error("1 +").message.startswith("not a valid expression: ")
    assert error("x" * MAX_LENGTH).message == "unknown name '" + "x" * MAX_LENGTH + "'"


def test_long_flat_expressions_need_no_recursion() -> None:
    # 199 chained operators: a recursive walker would be fine here, but an iterative one
    # stays fine when the caller is itself deep in the stack (e.g. inside pydantic).
    text = " + ".join(["s"] * 200)
    assert shape(text) == ()
    assert lower(parse(text), {"s": ca.SX.sym("s")}).shape == (1, 1)


def test_non_ascii_is_refused_at_its_column() -> None:
    # Python would fold `ｐ` to `p` (NFKC): expressions are ASCII (issue 23, D7)
    e = error("v + θ + ｐ", {"θ": (), "v": (3,), "p": (2,)})
    assert (e.message, e.col) == ("non-ASCII character 'θ' (U+03B8); use ASCII", 5)


# ------------------------------------------------------------------------------------ lowering

rng = np.random.default_rng(7)


def _numeric(
    text: str, shapes: dict[str, tuple[int, ...]], groups: dict | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Lower ``text`` with random inputs of ``shapes``; return the value and the inputs."""
    syms = {
        k: ca.SX.sym(k, *(s if len(s) == 2 else (s[0] if s else 1, 1))) for k, s in shapes.items()
    }
    vals = {k: rng.uniform(0.2, 0.9, size=s) for k, s in shapes.items()}
    env: dict = dict(syms) | (groups or {})
    assert infer(parse(text), {k: v for k, v in shapes.items()} | _kinds(groups)) is not None
    out = ca.Function("f", list(syms.values()), [lower(parse(text), env)])
    args = [np.reshape(vals[k], syms[k].shape, order="F") for k in shapes]
    return np.array(out(*args)), vals


def _kinds(groups: dict | None) -> dict:
    return {k: Group(g.kind) for k, g in (groups or {}).items()}


def _col(x: np.ndarray) -> np.ndarray:
    return np.reshape(x, (-1, 1)) if np.ndim(x) <= 1 else np.asarray(x)


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


SH = {"v": (3,), "w": (3,), "p": (2,), "s": (), "A": (3, 3), "M": (3, 4), "N": (4, 2)}
NUMERIC = [
    ("sin(v) + cos(w) * tan(s)", lambda v, w, s, **_: np.sin(v) + np.cos(w) * np.tan(s)),
    (
        "asin(v) - acos(w) + atan(s)",
        lambda v, w, s, **_: np.arcsin(v) - np.arccos(w) + np.arctan(s),
    ),
    ("exp(v) / log(w) + sqrt(s)", lambda v, w, s, **_: np.exp(v) / np.log(w) + np.sqrt(s)),
    ("abs(v - w) + tanh(-v)", lambda v, w, **_: np.abs(v - w) + np.tanh(-v)),
    ("wrap(20 * v - 7)", lambda v, **_: _wrap(20 * v - 7)),
    ("atan2(v, s - 1)", lambda v, s, **_: np.arctan2(v, s - 1)),
    ("min(v, w) + max(s, w)", lambda v, w, s, **_: np.minimum(v, w) + np.maximum(s, w)),
    ("clip(v, 0.4, s)", lambda v, s, **_: np.clip(v, 0.4, s)),
    ("norm(v) + dot(v, w)", lambda v, w, **_: np.linalg.norm(v) + v @ w),
    ("cross(v, w)", lambda v, w, **_: np.cross(v, w)),
    ("cross(p, v[1:])", lambda p, v, **_: p[0] * v[2] - p[1] * v[1]),
    ("hat(v) @ w", lambda v, w, **_: np.cross(v, w)),
    ("hat(s) @ p", lambda s, p, **_: np.array([[0, -s], [s, 0]]) @ p),
    ("diag(v) @ A + diag(diag(A))", lambda v, A, **_: np.diag(v) @ A + np.diag(np.diag(A))),
    ("v ** 3 + s ** -0.5", lambda v, s, **_: v**3 + s**-0.5),
    ("-v + +w", lambda v, w, **_: -v + w),
    ("A @ v", lambda A, v, **_: A @ v),
    ("A @ M @ N", lambda A, M, N, **_: A @ M @ N),
    ("v @ M", lambda v, M, **_: v @ M),
    ("v @ w", lambda v, w, **_: v @ w),
    ("M.T @ v + v.T @ M", lambda M, v, **_: M.T @ v + v @ M),
    ("M.T", lambda M, **_: M.T),
    ("[[s, 1], [v[0], 2]] @ p", lambda s, v, p, **_: np.array([[s, 1], [v[0], 2]]) @ p),
    ("[s, v[2], 3]", lambda s, v, **_: np.array([s, v[2], 3])),
    ("v[-1] + v[0:2] @ p", lambda v, p, **_: v[-1] + v[0:2] @ p),
    ("v[::-1]", lambda v, **_: v[::-1]),
    ("M[1]", lambda M, **_: M[1]),
    ("M[:, 2]", lambda M, **_: M[:, 2]),
    ("M[1, 3] + M[-1, -1]", lambda M, **_: M[1, 3] + M[-1, -1]),
    ("M[0:2, 1:4]", lambda M, **_: M[0:2, 1:4]),
    ("M[1, ::2]", lambda M, **_: M[1, ::2]),
    ("M[1:, 0]", lambda M, **_: M[1:, 0]),
    ("pi * e1 + 2 * e3", lambda **_: np.pi * np.array([1, 0, 0]) + 2 * np.array([0, 0, 1])),
]


@pytest.mark.parametrize(("text", "reference"), NUMERIC, ids=[t for t, _ in NUMERIC])
def test_lowering_matches_numpy(text: str, reference) -> None:
    got, vals = _numeric(text, SH)
    want = _col(reference(**vals))
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def _rot(theta: float) -> np.ndarray:
    return np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])


def test_group_attributes_lower_to_their_fields() -> None:
    th, t, q, p = ca.SX.sym("th"), ca.SX.sym("t", 2), ca.SX.sym("q"), ca.SX.sym("p", 2)
    Rq = ca.vertcat(ca.horzcat(ca.cos(q), -ca.sin(q)), ca.horzcat(ca.sin(q), ca.cos(q)))
    R3, t3 = ca.SX.sym("R3", 3, 3), ca.SX.sym("t3", 3)
    env = {
        "X": GroupValue(
            "SE2",
            ca.vertcat(ca.horzcat(ca.cos(th), -ca.sin(th)), ca.horzcat(ca.sin(th), ca.cos(th))),
            t,
            th,
        ),
        "Q": GroupValue("SO2", Rq),  # no theta: recovered from R
        "P": GroupValue("SE3", R3, t3),
        "S": GroupValue("SO3", R3),
        "p": p,
        "ref": {"position": t3, "yaw": q},
    }
    exprs = {
        "a": "X.R @ p + X.t",
        "b": "[X.x * X.theta, X.y]",
        "c": "Q + Q.theta + wrap(X.theta + 4)",
        "d": "Q.R.T @ p",
        "e": "P.R @ P.t + S.T @ ref.position * ref.yaw",
    }
    out = [lower(parse(x), env) for x in exprs.values()]
    f = ca.Function("g", [th, t, q, p, R3, t3], out)
    thv, tv, qv, pv = 2.5, rng.normal(size=2), -3.0, rng.normal(size=2)
    R3v, t3v = rng.normal(size=(3, 3)), rng.normal(size=3)
    a, b, c, d, e = (np.array(x).ravel() for x in f(thv, tv, qv, pv, R3v, t3v))
    np.testing.assert_allclose(a, _rot(thv) @ pv + tv)
    np.testing.assert_allclose(b, [tv[0] * thv, tv[1]])
    np.testing.assert_allclose(c, [2 * qv + _wrap(thv + 4)])
    np.testing.assert_allclose(d, _rot(qv).T @ pv)
    np.testing.assert_allclose(e, R3v @ t3v + R3v.T @ t3v * qv)


def test_lowering_the_quadrotor_model() -> None:
    R, v, D = ca.SX.sym("R", 3, 3), ca.SX.sym("v", 3), ca.SX.sym("D", 3)
    T, m, g = ca.SX.sym("T"), ca.SX.sym("m"), ca.SX.sym("g")
    env = {"R": GroupValue("SO3", R), "v": v, "thrust": T, "m": m, "g": g, "D": D}
    f = ca.Function("quad", [R, v, D, T, m, g], [lower(parse(QUAD), env)])
    Rv, vv, Dv = rng.normal(size=(3, 3)), rng.normal(size=3), rng.uniform(size=3)
    want = Rv @ (12.0 / 1.5 * np.array([0, 0, 1]) - np.diag(Dv) @ Rv.T @ vv / 1.5)
    want -= 9.81 * np.array([0, 0, 1])
    got = np.array(f(Rv, vv, Dv, 12.0, 1.5, 9.81)).ravel()
    np.testing.assert_allclose(got, want)


def test_lower_reports_shape_errors_itself() -> None:
    with pytest.raises(ExpressionError, match="cannot add"):
        lower(parse("v + p"), {"v": ca.SX.sym("v", 3), "p": ca.SX.sym("p", 2)})
    with pytest.raises(ExpressionError, match="unknown name 'q'"):
        lower(parse("q"), {})


# ---------------------------------------------------------------------------------------- fuzz

FUZZ_ENV = {"v": (3,), "s": (), "A": (3, 3), "X": Group("SE2"), "ref": Namespace({"p": (3,)})}
LOWER_ENV = {
    "v": ca.SX.sym("v", 3),
    "s": ca.SX.sym("s"),
    "A": ca.SX.sym("A", 3, 3),
    "X": GroupValue("SE2", ca.SX.sym("R", 2, 2), ca.SX.sym("t", 2), ca.SX.sym("th")),
    "ref": {"p": ca.SX.sym("rp", 3)},
}
TOKENS = (
    "v s A X ref pi e1 1 2.5 -1 + - * / ** @ ( ) [ ] , : . .T .R .t .x .theta .p sin norm "
    "dot cross hat diag clip atan2 wrap __class__ lambda if else for in < = ' 0 3 -4 [0] [1:] "
    "[:, 0] x"
).split()
atoms = st.sampled_from(["v", "s", "A", "X.t", "X.theta", "ref.p", "pi", "e2", "1", "0.5"])
exprs = st.recursive(
    atoms,
    lambda sub: st.one_of(
        st.tuples(sub, st.sampled_from("+-*/@"), sub).map(lambda t: f"({t[0]} {t[1]} {t[2]})"),
        st.tuples(st.sampled_from(["sin", "norm", "hat", "diag", "wrap"]), sub).map(
            lambda t: f"{t[0]}({t[1]})"
        ),
        st.tuples(st.sampled_from(["dot", "cross", "min", "atan2"]), sub, sub).map(
            lambda t: f"{t[0]}({t[1]}, {t[2]})"
        ),
        st.tuples(sub, st.sampled_from(["[0]", "[-1]", "[1:]", "[:, 0]", ".T", " ** 2"])).map(
            "".join
        ),
        st.lists(sub, min_size=1, max_size=3).map(lambda xs: "[" + ", ".join(xs) + "]"),
    ),
    max_leaves=12,
)


def _only_expression_errors(text: str) -> None:
    try:
        node = parse(text)
        infer(node, FUZZ_ENV)
    except ExpressionError:
        return
    lower(node, LOWER_ENV)  # what infer accepts, lowering must build


FUZZ = settings(
    max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck)
)


@FUZZ
@given(st.text(alphabet="vsAX.()[]+-*/@,:0123456789eT_ sincoabl'\"", max_size=40))
def test_fuzz_random_text(text: str) -> None:
    _only_expression_errors(text)


@FUZZ
@given(st.lists(st.sampled_from(TOKENS), max_size=25))
def test_fuzz_token_soup(tokens: list[str]) -> None:
    _only_expression_errors(" ".join(tokens))
    _only_expression_errors("".join(tokens))


@FUZZ
@given(exprs)
def test_fuzz_well_formed_expressions(text: str) -> None:
    _only_expression_errors(text)


def test_fuzz_is_fast() -> None:
    start = time.thread_time()  # CPU time: the unit suite waits for a core at idle priority
    for n in range(300):
        _only_expression_errors(
            "".join(TOKENS[(n * 7 + k * 13) % len(TOKENS)] for k in range(n % 30))
        )
    assert time.thread_time() - start < 2.0
