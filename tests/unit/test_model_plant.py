"""The plant for any model (service.sim.model_plant): parameter overrides in the plant only,
actuator clipping, and a current that carries a kinematic model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.load import load_problem
from service.sim.model_plant import Plant, parse_parameter


def test_parse_parameter_reads_numbers_and_vectors() -> None:
    assert parse_parameter("m=12") == ("m", 12.0)
    assert parse_parameter("current=0.3,-0.1") == ("current", [0.3, -0.1])
    assert parse_parameter("D=[0.1, 0.2, 0.3]") == ("D", [0.1, 0.2, 0.3])
    for bad in ("m", "=3", "m=", "m=heavy", "m=nan"):
        with pytest.raises(ValueError):
            parse_parameter(bad)


def test_a_heavier_boat_accelerates_less_under_the_same_thrust() -> None:
    boat = load_problem("problems/boat.yaml")
    own, heavy = Plant(boat), Plant(boat, parameters={"m": 16.0})
    for p in (own, heavy):
        p.step([8.0, 0.0], 0.5)
    u_own, u_heavy = own.x["nu"][0], heavy.x["nu"][0]
    assert u_own > 0.0 and u_heavy > 0.0
    assert u_heavy == pytest.approx(u_own / 2.0, rel=0.1)  # a = (X - Xu u) / m, u small


def test_an_override_is_checked_against_the_model() -> None:
    boat = load_problem("problems/boat.yaml")
    with pytest.raises(ValueError, match="no parameter 'mass'"):
        Plant(boat, parameters={"mass": 3.0})
    with pytest.raises(ValueError, match="shape"):
        Plant(boat, parameters={"current": [1.0, 2.0, 3.0]})


def test_controls_are_clipped_into_their_bounds_and_counted() -> None:
    rover = load_problem("problems/rover.yaml")
    fast, limit = Plant(rover), Plant(rover)
    fast.step([5.0, 0.0], 1.0)  # v max is 1.2 m/s
    limit.step([1.2, 0.0], 1.0)
    np.testing.assert_allclose(fast.x["pose"], limit.x["pose"], atol=1e-12)
    assert (fast.clipped, fast.steps) == (1, 1) and limit.clipped == 0


def test_a_current_carries_a_stopped_rover_along() -> None:
    rover = load_problem("problems/rover.yaml")
    plant = Plant(rover, state={"pose": [1.0, 2.0, math.pi / 3]}, wind=[0.3, -0.2])
    for _ in range(10):
        plant.step([0.0, 0.0], 0.1)
    np.testing.assert_allclose(plant.x["pose"], [1.3, 1.8, math.pi / 3], atol=1e-12)


def test_wind_needs_a_position() -> None:
    cartpole = load_problem("problems/cartpole.yaml")
    if cartpole.position is not None:
        pytest.skip("cartpole has a position")
    with pytest.raises(ValueError, match="needs a model with a position"):
        Plant(cartpole, wind=[1.0])
