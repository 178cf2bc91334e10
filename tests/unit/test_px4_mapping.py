"""The `px4:` block: validated by the problem schema, implied for multicopters, and the same
setpoints for the quadrotor preset and its expansion as an expression model."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from schemas.load import load_problem
from schemas.problem import Problem
from schemas.px4 import mapping_for
from service.bridge.mapping import SetpointMap
from service.bridge.setpoint import (
    NedSetpoint,
    VelocityBodySetpoint,
    edge_from_problem,
    px4_refusal,
)
from service.sim.vehicle import simulated_model


def _rover(px4: dict) -> dict:
    data = yaml.safe_load(open("problems/rover.yaml"))
    data["px4"] = px4
    return data


def test_quadrotor_expression_sends_the_setpoints_of_circle_yaml_s_preset() -> None:
    preset = edge_from_problem(load_problem("problems/circle.yaml"))
    written = edge_from_problem(load_problem("problems/quadrotor_expression.yaml"))
    rng = np.random.default_rng(4)
    for _ in range(50):
        u = {"omega": list(rng.uniform(-4.0, 4.0, 3)), "thrust": [float(rng.uniform(-2, 30))]}
        a, b = preset.rates(u), written.rates(u)
        np.testing.assert_allclose(a.rates_deg, b.rates_deg, atol=1e-12)
        assert a.thrust == pytest.approx(b.thrust, abs=1e-12)
        assert a.projected == b.projected
    assert preset.level(30.0) == written.level(30.0)


def test_the_simulator_flies_the_expansion_with_the_preset_s_vehicle() -> None:
    preset = simulated_model(load_problem("problems/circle.yaml"))
    written = simulated_model(load_problem("problems/quadrotor_expression.yaml"))
    assert preset is not None and written is not None
    assert written.model_dump() == preset.model_dump()


def test_a_rover_has_no_implied_mapping_and_the_refusal_says_what_to_add() -> None:
    rover = load_problem("problems/rover.yaml")
    assert mapping_for(rover) is None
    msg = px4_refusal(rover)
    assert msg is not None and "px4:" in msg and "graphmpc run" in msg


def test_a_written_mapping_is_checked_for_names_and_shapes() -> None:
    ok = Problem.model_validate(
        _rover({"setpoint": "velocity_body", "velocity": "[v, 0, 0]", "yaw_rate": "w"})
    )
    assert ok.px4 is not None and ok.px4.setpoint == "velocity_body"
    with pytest.raises(ValidationError, match=r"px4.velocity: shape \(2,\)"):
        Problem.model_validate(
            _rover({"setpoint": "velocity_body", "velocity": "[v, 0]", "yaw_rate": "w"})
        )
    with pytest.raises(ValidationError, match="px4.yaw_rate"):
        Problem.model_validate(
            _rover({"setpoint": "velocity_body", "velocity": "[v, 0, 0]", "yaw_rate": "speed"})
        )
    with pytest.raises(ValidationError, match="px4.velocity: unknown function"):
        Problem.model_validate(
            _rover({"setpoint": "velocity_body", "velocity": "__import__('os')", "yaw_rate": "w"})
        )
    with pytest.raises(ValidationError, match="setpoint"):
        Problem.model_validate(_rover({"setpoint": "motors", "velocity": "v"}))


ROVER_PX4 = {"setpoint": "velocity_body", "velocity": "[v, 0, 0]", "yaw_rate": "w"}


def test_a_rover_with_a_velocity_body_block_is_flown_by_body_velocity() -> None:
    rover = Problem.model_validate(_rover(ROVER_PX4))
    assert px4_refusal(rover) is None
    edge = edge_from_problem(rover)
    sp = edge.rates({"v": [0.8], "w": [0.5]})
    assert isinstance(sp, VelocityBodySetpoint)
    # FLU -> FRD: forward stays, a counter-clockwise yaw rate is negative about FRD's z (down)
    assert (sp.forward, sp.right, sp.down) == pytest.approx((0.8, 0.0, 0.0))
    assert sp.yawspeed_deg == pytest.approx(-np.degrees(0.5))
    assert edge.rates({"v": [3.0], "w": [0.0]}).projected  # v max is 1.2: clipped
    stop = edge.level(45.0, "failsafe")
    assert isinstance(stop, VelocityBodySetpoint) and stop.forward == 0.0 == stop.yawspeed_deg


def test_the_simulator_inverts_the_mapping_into_the_rover_s_controls() -> None:
    rover = Problem.model_validate(_rover(ROVER_PX4))
    m = SetpointMap(rover, rover.px4)
    lo, hi = np.array([-0.3, -1.5]), np.array([1.2, 1.5])
    x = {"pose": [1.0, 2.0, 0.3]}
    u = m.controls_for({"velocity": [0.7, 0.0, 0.0], "yaw_rate": [-0.4]}, x, lo, hi)
    np.testing.assert_allclose(u, [0.7, -0.4], atol=1e-9)
    fast = m.controls_for({"velocity": [5.0, 0.0, 0.0], "yaw_rate": [0.0]}, x, lo, hi)
    np.testing.assert_allclose(fast, [1.2, 0.0], atol=1e-9)  # the actuator's limit


def test_the_bridge_refuses_a_mapping_it_cannot_read_the_state_of() -> None:
    data = yaml.safe_load(open("problems/car.yaml"))
    data["px4"] = {"setpoint": "velocity_body", "velocity": "[v, 0, 0]", "yaw_rate": "0"}
    car = Problem.model_validate(data)  # its steering angle is no PX4 telemetry
    msg = px4_refusal(car)
    assert msg is not None and "px4.setpoint velocity_body" in msg and "graphmpc run" in msg
    with pytest.raises(ValueError, match="px4.setpoint velocity_body"):
        edge_from_problem(car)


def test_a_written_attitude_rate_mapping_reads_state_and_controls() -> None:
    data = yaml.safe_load(open("problems/quadrotor_expression.yaml"))
    # a thrust scaled by the body z's vertical part: reads the state R as well as the controls
    data["px4"] = {
        "setpoint": "attitude_rate",
        "body_rate": "omega",
        "thrust": "thrust / (m * g) * 0.4 * dot(R @ e3, e3)",
        "hover_thrust": 0.4,
    }
    edge = edge_from_problem(Problem.model_validate(data))
    u = {"omega": [0.1, 0.0, 0.0], "thrust": [9.81]}
    level = {"R": [1.0, 0.0, 0.0, 0.0], "p": [0.0, 0.0, 1.0], "v": [0.0, 0.0, 0.0]}
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)  # a 60 degree roll: body z's vertical part 1/2
    tilted = dict(level, R=[c, s, 0.0, 0.0])
    assert edge.rates(u, x=level).thrust == pytest.approx(0.4)
    assert edge.rates(u, x=tilted).thrust == pytest.approx(0.2)
    assert edge.rates(u, x=level).rates_deg[0] == pytest.approx(np.degrees(0.1))
    assert edge.level(0.0).thrust == 0.4
    with pytest.raises(ValueError, match="reads the state"):
        edge.rates(u)  # a playback step without its state is no setpoint


POINT = {
    "name": "point",
    "model": {"type": "expression", "position": "p", "dynamics": {"p": "v", "v": "a"}},
    "state": {"p": "R3", "v": "R3"},
    "controls": {"a": {"dim": 3, "min": [-3.0] * 3, "max": [3.0] * 3}},
    "horizon": {"steps": 10, "dt": 0.1},
    "reference": {"type": "hover", "position": [0.0, 0.0, 1.0]},
    "factors": [{"type": "dynamics", "sigma": {"p": 0.01, "v": 0.01}}],
    "initial_state": {"p": [0.0, 0.0, 1.0], "v": [0.0, 0.0, 0.0]},
}


def test_a_velocity_ned_mapping_of_a_point_is_a_ned_setpoint_px4_flies() -> None:
    data = dict(POINT, px4={"setpoint": "velocity_ned", "velocity": "v + 0.5 * a", "yaw": "0.5"})
    point = Problem.model_validate(data)
    assert px4_refusal(point) is None
    edge = edge_from_problem(point)
    x = {"p": [0.0, 0.0, 1.0], "v": [1.0, 2.0, 0.5]}
    sp = edge.rates({"a": [2.0, 0.0, -1.0]}, x=x)
    assert isinstance(sp, NedSetpoint) and sp.kind == "velocity"
    # ENU (2, 2, 0) -> NED (north 2, east 2, down 0); heading 0.5 rad from east
    assert (sp.north, sp.east, sp.down) == pytest.approx((2.0, 2.0, 0.0))
    assert sp.yaw_deg == pytest.approx(90.0 - np.degrees(0.5))
    keep = dict(POINT, px4={"setpoint": "position_ned", "position": "p"})
    sp = edge_from_problem(Problem.model_validate(keep)).rates({"a": [0.0] * 3}, x=x)
    assert sp.kind == "position" and np.isnan(sp.yaw_deg)  # no yaw: PX4 keeps the heading
    assert sp.down == pytest.approx(-1.0)


def test_a_two_dimensional_ned_setpoint_is_refused_naming_the_field() -> None:
    data = dict(POINT, px4={"setpoint": "velocity_ned", "velocity": "[v[0], v[1]]"})
    msg = px4_refusal(Problem.model_validate(data))
    assert msg is not None and "px4.velocity" in msg and "3-D" in msg
