"""The factor catalogue (service/catalogue.py): what ProblemInfo tells a client about every named
factor, built from the real compiled graph of real problem files."""

from __future__ import annotations

from pathlib import Path

import pytest

from schemas.load import parse_problem
from schemas.messages import FactorInfo, Plan, ProblemInfo
from service.catalogue import catalogue, catalogue_id
from service.server.instance import Instance

PROBLEMS = Path(__file__).parents[2] / "problems"


def _instance(name: str, text: str | None = None) -> Instance:
    text = text if text is not None else (PROBLEMS / f"{name}.yaml").read_text()
    return Instance(name, parse_problem(text, name), text)


@pytest.fixture(scope="module")
def circle() -> Instance:
    return _instance("circle")


@pytest.fixture(scope="module")
def rover() -> Instance:
    return _instance("rover")


def _by_name(info: ProblemInfo) -> dict[str, FactorInfo]:
    return {f.name: f for f in info.catalogue}


def _vars(f: FactorInfo) -> set[tuple[str, int]]:
    return {(v.component, v.step) for v in f.variables}


def test_every_residual_name_has_one_entry_in_graph_order(circle):
    info = circle.info()
    assert [f.name for f in info.catalogue] == info.factors
    assert info.factors == list(circle.solver.factor_names)
    sol = circle.solver.solve(dict(circle.problem.initial_state), 0.0)
    assert set(sol.residuals) == set(_by_name(info))


def test_quadrotor_factors_connect_what_their_residuals_read(circle):
    cat = _by_name(circle.info())
    N = circle.problem.horizon.steps
    state = {"R", "p", "v"}
    x = lambda k: {(c, k) for c in state}  # noqa: E731
    u = lambda k: {("omega", k), ("thrust", k)}  # noqa: E731
    assert _vars(cat["initial"]) == x(0)
    assert _vars(cat["dynamics[3]"]) == x(3) | x(4) | u(3)
    assert _vars(cat["reference[5]"]) == x(5)
    assert _vars(cat["terminal"]) == x(N) and cat["terminal"].step == N
    assert _vars(cat["control_bounds[4]"]) == u(4)
    assert _vars(cat["control_rate[5]"]) == u(4) | u(5)
    # The vCBF (eq. 22) reads the acceleration: thrust along the body z of R, not the body rates.
    assert _vars(cat["vcbf[ball][7]"]) == x(7) | {("thrust", 7)}
    assert cat["vcbf[ball][7]"].group == "vcbf[ball]" and cat["dynamics[3]"].group == "dynamics"
    assert cat["vcbf[ball][7]"].hinge and cat["control_bounds[4]"].hinge
    assert not cat["dynamics[3]"].hinge and not cat["control_rate[5]"].hinge
    assert not any(f.hard for f in cat.values())


def test_rows_lie_in_their_stage_and_do_not_overlap(circle):
    compiled = circle.solver.compiled
    stage_rows = {k: s.stop - s.start for k, s in enumerate(compiled.program.step_rows)}
    by_step: dict[int, list[tuple[int, int]]] = {}
    for f in circle.info().catalogue:
        lo, hi = f.rows
        assert 0 <= lo < hi, f.name
        if f.kind != "control_rate":  # its own C++ factor
            assert hi <= stage_rows[f.step], f.name
            by_step.setdefault(f.step, []).append(f.rows)
    for rows in by_step.values():
        rows.sort()
        assert all(a[1] <= b[0] for a, b in zip(rows, rows[1:], strict=False))


def test_generic_factors_and_a_rover_read_what_their_expressions_name(rover):
    cat = _by_name(rover.info())
    # the rover's pose moves with its speed control: its CBF reads v_k, not the yaw rate w_k
    assert _vars(cat["cbf[rock][3]"]) == {("pose", 3), ("v", 3)}
    assert _vars(cat["dynamics[3]"]) == {("pose", 3), ("pose", 4), ("v", 3), ("w", 3)}
    text = (PROBLEMS / "cartpole.yaml").read_text()
    cart = _by_name(_instance("cartpole", text).info())
    assert _vars(cart["dynamics[2]"]) == {("q", 2), ("dq", 2), ("q", 3), ("dq", 3), ("F", 2)}


def test_hard_constraints_are_flagged(rover):
    text = (PROBLEMS / "rover.yaml").read_text()
    hard = text.replace("sigma: 0.02}", "sigma: 0.02, hard: true}")
    assert hard != text
    cat = _by_name(_instance("rover", hard).info())
    assert cat["cbf[rock][3]"].hard and cat["cbf[rock][3]"].hinge
    assert not cat["control_bounds[3]"].hard and not cat["dynamics[3]"].hard


def test_catalogue_id_follows_the_problem_in_force(rover):
    info = rover.info()
    assert len(info.catalogue_id) == 16
    assert catalogue_id(info.yaml, info.catalogue) == info.catalogue_id
    # another YAML (an obstacle moved) is another problem, even with the same graph
    moved = info.yaml.replace("center: [2.0, -0.35]", "center: [2.0, -0.45]")
    assert moved != info.yaml
    assert catalogue_id(moved, info.catalogue) != info.catalogue_id
    assert catalogue_id(info.yaml, info.catalogue[:-1]) != info.catalogue_id


def test_swap_changes_the_id_and_plans_carry_it():
    inst = _instance("rover")
    before = inst.info().catalogue_id
    reply = inst.solve(_request(inst))
    plan = inst.plan(reply, seq=3)
    assert isinstance(plan, Plan) and (plan.catalogue_id, plan.seq) == (before, 3)
    text = (PROBLEMS / "rover.yaml").read_text().replace("steps: 20", "steps: 12")
    after = inst.swap(text)
    assert after.catalogue_id != before and after.steps == 12
    assert max(f.step for f in after.catalogue) == 12
    assert inst.plan(inst.solve(_request(inst))).catalogue_id == after.catalogue_id


def test_problem_info_round_trips_as_json(circle):
    info = circle.info()
    back = ProblemInfo.model_validate_json(info.model_dump_json())
    assert back.catalogue == info.catalogue and back.catalogue_id == info.catalogue_id


def test_catalogue_is_a_pure_function_of_the_compiled_graph(circle):
    again = catalogue(circle.solver.compiled)
    assert again == circle.info().catalogue


def _request(inst: Instance):
    from schemas.messages import SolveRequest

    return SolveRequest(state=dict(inst.problem.initial_state), t=0.0)
