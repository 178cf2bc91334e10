"""`neighbours:` in the problem file (errors naming the field) and its compiled barrier: slots
written per tick as kernel parameters, an off slot exactly zero, an on slot kept its distance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from schemas.load import ProblemError, parse_problem
from service import parameters
from service.solver import Solver

ROVER = Path("problems/fleet/rover_a.yaml")


def _with(**neighbours) -> str:
    data = yaml.safe_load(ROVER.read_text())
    data["neighbours"].update(neighbours)
    return yaml.safe_dump(data)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"instances": []}, "neighbours.instances"),
        ({"instances": ["rover a"]}, "neighbours.instances"),
        ({"slots": 0}, "neighbours.slots"),
        ({"slots": 17}, "neighbours.slots"),
        ({"radius": -0.1}, "neighbours.radius"),
        ({"speed_bound": 0}, "neighbours.speed_bound"),
        ({"stale_after": 0}, "neighbours.stale_after"),
        ({"typo": 1}, "neighbours.typo"),
        ({"gamma": 0.5}, "neighbours.gamma"),  # the rover's velocity is a control
    ],
)
def test_bad_neighbours_name_their_field(change: dict, field: str) -> None:
    with pytest.raises(ProblemError) as e:
        parse_problem(_with(**change), "rover_a.yaml")
    assert field in str(e.value), str(e.value)


def test_neighbours_need_a_position() -> None:
    text = Path("problems/cartpole.yaml").read_text()
    data = yaml.safe_load(text)
    data["neighbours"] = yaml.safe_load(ROVER.read_text())["neighbours"]
    with pytest.raises(ProblemError, match="neighbours: needs a model with a position"):
        parse_problem(yaml.safe_dump(data), "cartpole.yaml")


def test_defaults() -> None:
    spec = parse_problem(ROVER.read_text(), str(ROVER)).neighbours
    assert spec is not None and spec.own_radius == spec.radius == 0.3
    assert spec.safe_distance == pytest.approx(0.7)


@pytest.fixture(scope="module")
def solver() -> Solver:
    return Solver(parse_problem(ROVER.read_text(), str(ROVER)))


def _gap(sol, centre: np.ndarray) -> float:
    return min(float(np.linalg.norm(np.array(s["pose"][:2]) - centre)) for s in sol.states)


def test_off_slots_add_nothing_and_an_on_slot_keeps_its_distance(solver: Solver) -> None:
    p = solver.problem
    N, d = p.horizon.steps, 2
    slots = p.neighbours.slots
    assert sum(n.startswith("neighbour[") for n in solver.factor_names) == slots * N
    # a neighbour standing on this rover's line, 1.2 m ahead
    x0 = np.array(p.initial_state["pose"][:2])
    heading = p.initial_state["pose"][2]
    centre = x0 + 1.2 * np.array([np.cos(heading), np.sin(heading)])
    on = (np.tile(centre, (N + 1, 1)), np.zeros((N + 1, d)), np.full(N + 1, 0.7))

    def solve(windows):
        parameters.set_neighbours(solver.program, windows, d)
        solver.reset()
        return solver.solve(dict(p.initial_state), 0.0)

    free = solve([None] * slots)
    assert all(v == 0.0 for k, v in free.residuals.items() if k.startswith("neighbour["))
    assert _gap(free, centre) < 0.7  # the line runs through it
    avoided = solve([None, on, None])
    assert _gap(avoided, centre) >= 0.7 - p.solver.constraint_tolerance
    # written per tick: switched off again, the same kernel plans through it
    assert _gap(solve([None] * slots), centre) == pytest.approx(_gap(free, centre), abs=1e-9)
    with pytest.raises(ValueError, match="3 neighbour slots, 1 windows"):
        parameters.set_neighbours(solver.program, [None], d)


def test_a_hard_slot_keeps_its_neighbour_and_one_given_to_another_starts_cold(
    solver: Solver,
) -> None:
    from service.fleet.neighbours import Shape
    from service.fleet.slots import neighbourhood_for, write_slots

    p = solver.problem
    assert p.neighbours is not None and p.neighbours.hard
    hood = neighbourhood_for("fleet_rover_a", p)
    assert hood is not None
    x0 = np.array(p.initial_state["pose"][:2])
    heading = p.initial_state["pose"][2]
    ahead = np.array([np.cos(heading), np.sin(heading)])

    def stand(name: str, metres: float) -> None:  # a neighbour standing on a's line
        hood.set_shape(name, Shape.of(p))
        pose = [*(x0 + metres * ahead).tolist(), 0.0]
        plan = {"t": 0.0, "status": "ok", "states": [{"pose": pose}] * (p.horizon.steps + 1)}
        assert hood.offer(name, json.dumps(plan))

    for name, metres in [("fleet_rover_b", 1.2), ("fleet_rover_c", 4.0), ("fleet_rover_d", 5.0)]:
        stand(name, metres)
    stand("fleet_rover_e", 8.0)  # a fourth: beyond the three slots
    state = dict(p.initial_state)
    solver.reset()
    write_slots(solver, hood, 0.0, state)
    assert hood.occupants == ["fleet_rover_b", "fleet_rover_c", "fleet_rover_d"]
    assert hood.reassigned == [0, 1, 2]
    solver.solve(state, 0.0)
    rows = next(f for f in solver.multipliers.families if f.kind == "neighbour")
    assert rows.lam[0].max() > 0.0  # b, on the line, holds the plan back
    rows.lam[2] = 1.0  # as if d's barrier had been active too
    kept = rows.lam[0].copy()
    # e comes nearer than c and d: it takes d's slot (b and c keep theirs, whatever the order)
    stand("fleet_rover_e", 3.0)
    write_slots(solver, hood, 0.0, state)
    assert hood.occupants == ["fleet_rover_b", "fleet_rover_c", "fleet_rover_e"]
    assert hood.reassigned == [2]
    assert np.array_equal(rows.lam[0], kept)  # b's multipliers are still b's
    assert np.all(rows.lam[2] == 0.0) and np.array_equal(
        rows.s[2], np.broadcast_to(rows.s0[2], rows.s[2].shape)
    )
