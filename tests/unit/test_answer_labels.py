"""Every answer names the compiled problem that computed it (issue 23, D1): a Solution, its
SolveReply and Plan carry the catalogue_id of the solver that solved, whatever was swapped in
between the solve and the publish."""

from __future__ import annotations

from pathlib import Path

from schemas.load import parse_problem
from schemas.messages import SolveRequest
from service.server.instance import Instance

CIRCLE = (Path(__file__).parents[2] / "problems" / "circle.yaml").read_text()
BALL2 = "  - {name: ball2, shape: sphere, center: [-2.0, 0.0, 1.0], radius: 0.3}\n"
TWO_BALLS = CIRCLE.replace("initial_state:", BALL2 + "initial_state:", 1)


def _request(inst: Instance) -> SolveRequest:
    return SolveRequest(state=dict(inst.problem.initial_state), t=0.0)


def test_a_plan_published_after_a_swap_keeps_the_id_of_the_problem_that_solved():
    assert TWO_BALLS != CIRCLE and "ball2" in TWO_BALLS
    inst = Instance("circle", parse_problem(CIRCLE, "circle"), CIRCLE)
    old = inst.info()
    reply = inst.solve(_request(inst))
    assert reply.catalogue_id == old.catalogue_id != ""
    new = inst.swap(TWO_BALLS)
    assert new.catalogue_id != old.catalogue_id
    # the plan of the solve that ran on the old problem is published after the swap
    plan = inst.plan(reply, seq=7)
    assert plan.catalogue_id == old.catalogue_id and plan.seq == 7
    assert set(plan.residuals) == set(old.factors)
    assert not any("ball2" in name for name in plan.residuals)
    fresh = inst.plan(inst.solve(_request(inst)))
    assert fresh.catalogue_id == new.catalogue_id and set(fresh.residuals) == set(new.factors)


def test_a_solver_nobody_labelled_answers_with_an_empty_id():
    from service.solver import Solver

    problem = parse_problem(CIRCLE, "circle")
    sol = Solver(problem).solve(dict(problem.initial_state), 0.0)
    assert sol.catalogue_id == ""
    bad = Solver(problem)
    bad.catalogue_id = "abc"
    nan = {"R": [1, 0, 0, 0], "p": [float("nan"), 0, 1], "v": [0, 0, 0]}
    invalid = bad.solve(nan)
    assert invalid.status == "invalid_state" and invalid.catalogue_id == "abc"


def test_a_setpoint_names_the_plan_whose_control_it_flies():
    from service.bridge.records import setpoint_message
    from service.bridge.setpoint import AttitudeSetpoint, RateSetpoint

    for source in ("plan", "playback"):
        sp = setpoint_message(RateSetpoint((1.0, 2.0, 3.0), 0.5, source), 1.0, "abc")
        assert (sp.source, sp.catalogue_id) == (source, "abc")
    level = setpoint_message(AttitudeSetpoint(0.0, 0.0, 90.0, 0.45, "attitude_hold"), 1.0, "abc")
    assert level.catalogue_id == ""  # no plan's control
