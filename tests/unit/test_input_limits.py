"""What a problem file or request may ask for, counted on what it really holds (issue 23,
D6-D10): aliases expanded, identifiers in any script counted, ASCII expressions, reserved names
refused where names are declared, and a solve's obstacle overrides bounded by the problem's."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from schemas.load import ProblemError, parse_problem
from schemas.messages import SolveRequest
from service.errors import InputError
from service.server.limits import Limits

PROBLEMS = Path(__file__).parents[2] / "problems"
CIRCLE = (PROBLEMS / "circle.yaml").read_text()
EXPRESSION = (PROBLEMS / "quadrotor_expression.yaml").read_text()
# an expression factor whose residual a long string gives (its rows are never compiled here)
LONG = " + ".join(["v[0] * v[1]"] * 55)  # 439 tokens: 24 of them are 10,536


def _with_factors(extra: str) -> str:
    return CIRCLE.replace("obstacles:", extra + "obstacles:", 1)


def _refusal(text: str, limits: Limits | None = None) -> InputError:
    with pytest.raises(InputError) as e:
        (limits or Limits()).check_yaml(text)
    assert e.value.code == "limit_exceeded"
    return e.value


def test_an_aliased_expression_counts_at_every_use():
    """D6: 24 factors sharing one aliased list were counted once (10,536 tokens accepted)."""
    anchor = f"  - {{type: expression, name: r0, residual: &r ['{LONG}'], sigma: 1.0}}\n"
    aliased = anchor + "".join(
        f"  - {{type: expression, name: r{i}, residual: *r, sigma: 1.0}}\n" for i in range(1, 24)
    )
    written = "".join(
        f"  - {{type: expression, name: r{i}, residual: ['{LONG}'], sigma: 1.0}}\n"
        for i in range(24)
    )
    limits = Limits(max_factors=64)
    err_written = _refusal(_with_factors(written), limits)
    err_aliased = _refusal(_with_factors(aliased), limits)
    assert err_aliased.path == err_written.path and "max_expression_tokens" in err_aliased.message
    assert err_aliased.path.startswith("factors[")


def test_identifiers_in_any_script_are_counted():
    wide = "ｖ" * 3 + " + "  # full-width letters: one name each run, plus the operator
    text = EXPRESSION.replace('p: "v"', f'p: "{wide * 3000}v"')
    assert _refusal(text).path == "model.dynamics.p"


def test_a_parameter_matrix_written_with_aliases_is_refused_before_validation():
    """D8: a 7.8 kB swap holding a 1000 x 1000 parameter matrix through aliases."""
    row = "&r [" + ",".join(["0"] * 1000) + "]"
    matrix = "[" + row + "," + ",".join(["*r"] * 999) + "]"
    text = EXPRESSION.replace("D: [0.3, 0.3, 0.2]}", f"D: [0.3, 0.3, 0.2], W: {matrix}}}")
    assert len(text) < 8192  # validated in the service's process if it were not refused first
    # CPU time, not wall time: the unit suite runs at idle priority beside the system tests,
    # where a wall clock counts the seconds it waited for a core (1.04 s in a CI run)
    t0 = time.thread_time()
    err = _refusal(text)
    took = time.thread_time() - t0
    assert "max_expanded_values" in err.message and err.path == "yaml"
    assert took < 1.0, took  # not a timing test: pydantic on 10^6 numbers takes far longer
    small = Limits(max_expanded_values=10**7)
    err = _refusal(text, small)
    assert err.path == "model.parameters.W" and "max_parameter_values" in err.message


def test_every_shipped_problem_is_within_the_new_counts():
    for path in sorted(PROBLEMS.glob("*.yaml")):
        Limits().check_yaml(path.read_text())


@pytest.mark.parametrize("char", ["ｄ", "ｐ", "é", "\u00a0"])
def test_expression_text_is_ascii(char):
    """D7: Python folds `ｄelta` to `delta`; the file is refused, naming character and column."""
    text = EXPRESSION.replace('p: "v"', f'p: "v + 0 * {char}v"')
    with pytest.raises(ProblemError) as e:
        parse_problem(text)
    line = "\n".join(e.value.lines)
    assert "model.dynamics.p" in line and f"U+{ord(char):04X}" in line and "col 9" in line


@pytest.mark.parametrize("name", ["None", "True", "False", "lambda", "if"])
def test_reserved_names_are_refused_where_declared(name):
    """D9: `None` passed the name pattern, and its use failed with `NoneType values ...`."""
    text = EXPRESSION.replace("{m: 1.0,", f"{{'{name}': 2.0, m: 1.0,", 1)  # quoted: a string
    with pytest.raises(ProblemError) as e:
        parse_problem(text)
    line = "\n".join(e.value.lines)
    assert "model.parameters" in line and f"{name!r} is reserved" in line
    data = yaml.safe_load(CIRCLE)
    data["controls"][name] = data["controls"].pop("thrust")
    with pytest.raises(ProblemError) as e:
        parse_problem(yaml.safe_dump(data))
    assert "controls" in "\n".join(e.value.lines) and "is reserved" in "\n".join(e.value.lines)


def test_duplicate_obstacle_overrides_are_refused():
    """D10: 15,000 overrides of one obstacle were accepted."""
    one = {"name": "ball", "position": [0.0, 2.0, 1.0]}
    with pytest.raises(ValidationError) as e:
        SolveRequest(state={}, obstacles=[one, one])
    assert "ball" in str(e.value) and "more than once" in str(e.value)
    SolveRequest(state={}, obstacles=[one])


def test_a_solve_overrides_at_most_the_problems_obstacles():
    from service.server.instance import Instance

    inst = Instance("circle", parse_problem(CIRCLE), CIRCLE)
    state = dict(inst.problem.initial_state)
    ball = {"name": "ball", "position": [0.0, 2.0, 1.0]}
    assert inst.solve(SolveRequest(state=state, obstacles=[ball])).status in ("ok", "converged")
    many = [ball] + [{"name": f"b{i}", "position": [0.0, 0.0, 1.0]} for i in range(14_999)]
    with pytest.raises(InputError) as e:
        inst.solve(SolveRequest(state=state, obstacles=many))
    assert (e.value.code, e.value.path) == ("invalid_request", "obstacles")
    assert "15000 obstacle overrides; the problem has 1" in e.value.message
