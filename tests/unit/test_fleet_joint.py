"""bench/fleet_joint.py: the 4-rover swap as one problem file, checked as any problem is."""

from __future__ import annotations

from bench.fleet_joint import joint_yaml
from schemas.load import parse_problem


def test_the_joint_problem_is_a_valid_problem_of_every_rover_and_pair() -> None:
    p = parse_problem(joint_yaml("gtsam"), "fleet_joint")
    assert p.state == {f"pose_{n}": "SE2" for n in "abcd"}
    assert p.control_dim == 8 and p.solver.linear_solver == "gtsam"
    pairs = [f.name for f in p.factors if f.type == "barrier"]
    assert pairs == ["pair_ab", "pair_ac", "pair_ad", "pair_bc", "pair_bd", "pair_cd"]
    assert all(f.h.startswith(f"{1 / 0.7} - 1 / norm(") for f in p.factors if f.type == "barrier")
    lines = [f for f in p.factors if f.type == "expression"]
    assert len(lines) == 8 and sum(f.steps == "terminal" for f in lines) == 4
    # hard as the rovers' files declare: the pairwise barriers and the control bounds
    hard = {f.type: f.hard for f in p.factors if f.type in ("barrier", "control_bounds")}
    assert hard == {"barrier": True, "control_bounds": True}
