"""The expression features real models need: vector rows in list literals (stacking), the node
limit per row, lookup tables (`interp`), as shapes and as CasADi values."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from schemas.expressions import (
    MAX_NODES,
    MAX_TOTAL_NODES,
    ExpressionError,
    Lookup,
    Table,
    free_names,
    infer,
    parse,
)
from service.compiler.expressions import lower, table

ENV = {"v": (3,), "p": (6,), "s": (), "A": (3, 3), "kappa": Table(()), "track": Table((2,))}


def _error(text, env=ENV) -> ExpressionError:
    with pytest.raises(ExpressionError) as e:
        infer(parse(text), env)
    return e.value


def _value(text, **values):
    syms = {n: ca.SX.sym(n, *np.shape(v)) for n, v in values.items()}
    out = lower(parse(text), syms)
    f = ca.Function("f", list(syms.values()), [out])
    return np.asarray(f(*values.values())).ravel()


# ---------------------------------------------------------------------------------- stacking


@pytest.mark.parametrize(
    ("text", "shape"),
    [("[v, s]", (4,)), ("[s, v, p]", (10,)), ("[v, v]", (6,)), ("[p[0:3], p[3:6] - v]", (6,))],
)
def test_vector_rows_stack(text: str, shape: tuple[int, ...]) -> None:
    assert infer(parse(text), ENV) == shape


def test_a_stacked_literal_is_the_vertical_stack() -> None:
    v, p = np.array([1.0, 2.0, 3.0]), np.arange(6.0)
    got = _value("[v, 2 * s, p[3:6] - v]", v=v, s=5.0, p=p)
    np.testing.assert_array_equal(got, np.concatenate([v, [10.0], p[3:6] - v]))


def test_yaml_list_rows_may_be_vectors() -> None:
    node = parse(["v", "s", "p[0:2]"])
    assert infer(node, ENV) == (6,)


def test_matrix_elements_stay_scalars() -> None:
    assert _error("[A, s]").message.endswith("must be scalars or vectors, got (3, 3)")
    assert "matrix literal must be scalars" in _error("[[v, s], [s, s]]").message


# ----------------------------------------------------------------------------- node limits


def test_the_node_limit_holds_per_row_with_a_total() -> None:
    row = " + ".join(["s"] * 150)  # 299 nodes: one row within the limit
    assert infer(parse([row] * 9), ENV) == (9,)  # nine rows: 2691 nodes in all
    assert infer(parse("[" + ", ".join(["s * s"] * 100) + "]"), ENV) == (100,)
    big = " + ".join(["s"] * 250)  # 499 nodes
    assert parse_error([row, big]).message == f"expression has 499 nodes; at most {MAX_NODES}"
    assert parse_error("[s, " + big + "]").message == f"row 1 has 499 nodes; at most {MAX_NODES}"
    many = parse_error([row] * 14)  # 14 x 299 nodes
    assert many.message == f"expression has more than {MAX_TOTAL_NODES} nodes in all"


def parse_error(text) -> ExpressionError:
    with pytest.raises(ExpressionError) as e:
        parse(text)
    return e.value


# ---------------------------------------------------------------------------- lookup tables


def test_interp_reads_a_table_by_name() -> None:
    node = parse("interp(kappa, s) * v")
    assert isinstance(node.left, Lookup)  # type: ignore[union-attr]
    assert infer(node, ENV) == (3,)
    assert infer(parse("interp(track, s)"), ENV) == (2,)
    assert free_names(node) == {"kappa", "s", "v"}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("interp(kappa)", "interp() takes 2 argument(s), got 1"),
        ("interp(2, s)", "interp() takes a table's name first, e.g. interp(curvature, s)"),
        ("kappa + 1", "'kappa' is a lookup table; read it as interp(kappa, x)"),
        ("interp(s, s)", "'s' is not a lookup table (the problem's tables:)"),
        ("interp(kappa, v)", "interp() looks up a scalar, got (3,)"),
        ("interp(nope, s)", "unknown name 'nope'"),
    ],
)
def test_interp_errors(text: str, message: str) -> None:
    assert _error(text).message == message


@pytest.mark.parametrize("method", ["linear", "bspline"])
def test_tables_interpolate_differentiate_and_hold_their_ends(method: str) -> None:
    x = np.linspace(0.0, 3.0, 13)
    tab = table("k", method, x.tolist(), (x**2).tolist())
    s = ca.SX.sym("s")
    y = lower(parse("interp(k, s)"), {"k": tab, "s": s})
    f = ca.Function("f", [s], [y, ca.jacobian(y, s)])
    val, slope = (float(o) for o in f(1.1))
    exact = 1.1**2
    # linear: the chord between knots 1.0 and 1.25; bspline: the cubic through x^2, exact
    assert abs(val - exact) < (0.02 if method == "linear" else 1e-9)
    assert abs(slope - 2.2) < (0.3 if method == "linear" else 1e-9)
    ends = [float(f(a)[0]) for a in (-1.0, 5.0)]
    assert ends == pytest.approx([0.0, 9.0], abs=1e-12)  # held, not 0 or extrapolated


def test_a_vector_table_gives_one_output_per_row_of_values() -> None:
    tab = table("track", "linear", [0.0, 1.0, 2.0], [[0.0, 10.0, 20.0], [5.0, 5.0, 7.0]])
    s = ca.SX.sym("s")
    y = lower(parse("interp(track, s)"), {"track": tab, "s": s})
    np.testing.assert_allclose(np.asarray(ca.Function("f", [s], [y])(1.5)).ravel(), [15.0, 6.0])
