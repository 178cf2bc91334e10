"""NED/FRD <-> ENU/FLU: known motions give the right signs on both sides of the bridge."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.problem import QuadrotorModel
from service.frames import (
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    state_from_ned,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from service.rotations import matrix_to_euler, quat_to_matrix
from service.sim.plant import QuadrotorPlant

P = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED <-> ENU
F = np.diag([1.0, -1.0, -1.0])  # FRD <-> FLU
MODEL = QuadrotorModel(type="quadrotor", mass=1.0)
HOVER = MODEL.mass * MODEL.gravity

finite = st.floats(-10, 10, allow_nan=False)
quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: sum(x * x for x in q) > 0.01
)


def test_vectors():
    assert ned_to_enu([1.0, 2.0, 3.0]) == [2.0, 1.0, -3.0]
    assert enu_to_ned([2.0, 1.0, -3.0]) == [1.0, 2.0, 3.0]
    assert frd_to_flu([1.0, 2.0, 3.0]) == [1.0, -2.0, -3.0]
    assert flu_to_frd([1.0, -2.0, -3.0]) == [1.0, 2.0, 3.0]


def test_climb_is_up():
    # PX4 reports a climb as negative down velocity and altitude as negative down position.
    s = state_from_ned([0.0, 0.0, -5.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0, 0.0])
    assert s["p"][2] == 5.0 and s["v"][2] == 1.0
    # Flying north is +y in ENU, east is +x.
    assert ned_to_enu([1.0, 0.0, 0.0]) == [0.0, 1.0, -0.0]
    assert ned_to_enu([0.0, 1.0, 0.0]) == [1.0, 0.0, -0.0]


def test_known_attitudes():
    s2 = math.sqrt(0.5)
    # Level, nose north (NED identity) is a 90 degree yaw in ENU (x east, counter-clockwise).
    assert quat_ned_frd_to_enu_flu([1, 0, 0, 0]) == pytest.approx([s2, 0, 0, s2])
    # Level, nose east (NED heading 90) is the ENU identity.
    assert quat_ned_frd_to_enu_flu([s2, 0, 0, s2]) == pytest.approx([1, 0, 0, 0])
    assert quat_enu_flu_to_ned_frd([1, 0, 0, 0]) == pytest.approx([s2, 0, 0, s2])
    # Level, nose south-east (NED heading 135) faces ENU yaw -45.
    q = quat_ned_frd_to_enu_flu([math.cos(math.radians(67.5)), 0, 0, math.sin(math.radians(67.5))])
    assert math.degrees(matrix_to_euler(quat_to_matrix(q))[2]) == pytest.approx(-45.0)
    assert yaw_ned_to_enu(math.radians(135)) == pytest.approx(math.radians(-45))
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)


@settings(max_examples=200, deadline=None)
@given(quats)
def test_quaternion_matches_matrix_conversion(q):
    R_ned = quat_to_matrix(q)
    q_enu = quat_ned_frd_to_enu_flu(q)
    assert q_enu[0] >= 0 and abs(np.linalg.norm(q_enu) - 1) < 1e-9
    assert np.allclose(quat_to_matrix(q_enu), P @ R_ned @ F, atol=1e-9)
    # A body vector mapped to the world agrees on both sides.
    b = np.array([0.3, -1.2, 2.0])
    assert np.allclose(P @ (R_ned @ b), quat_to_matrix(q_enu) @ frd_to_flu(b), atol=1e-9)
    back = quat_enu_flu_to_ned_frd(q_enu)
    qn = np.asarray(q) / np.linalg.norm(q)
    assert abs(float(np.dot(back, qn))) == pytest.approx(1.0, abs=1e-9)  # same rotation (±q)


@given(st.lists(finite, min_size=3, max_size=3))
def test_vector_conversions_are_involutions(v):
    assert ned_to_enu(enu_to_ned(v)) == pytest.approx(v)
    assert frd_to_flu(flu_to_frd(v)) == pytest.approx(v)


def _fly(rates_frd, seconds=0.5, q_ned=(1.0, 0.0, 0.0, 0.0)):
    """Fly a plant (ENU/FLU) with a body-rate command given the PX4 way (FRD)."""
    plant = QuadrotorPlant(MODEL, R=quat_ned_frd_to_enu_flu(q_ned), p=[0, 0, 10])
    n = 100
    for _ in range(n):
        plant.step(frd_to_flu(rates_frd), HOVER, seconds / n)
    for _ in range(n):
        plant.step([0, 0, 0], HOVER, seconds / n)
    return plant


def test_positive_frd_yaw_rate_turns_clockwise_from_above():
    plant = _fly([0.0, 0.0, 0.5], seconds=1.0)
    q_ned = quat_enu_flu_to_ned_frd(plant.state()["R"])
    heading = matrix_to_euler(quat_to_matrix(q_ned))[2]
    assert heading == pytest.approx(0.5, abs=1e-6)  # NED heading grows: north -> east
    assert matrix_to_euler(plant.R)[2] == pytest.approx(math.pi / 2 - 0.5, abs=1e-6)


def test_positive_frd_pitch_rate_is_nose_up_and_moves_backwards():
    plant = _fly([0.0, 0.3, 0.0])
    q_ned = quat_enu_flu_to_ned_frd(plant.state()["R"])
    assert matrix_to_euler(quat_to_matrix(q_ned))[1] > 0.1  # pitch up
    v_ned = enu_to_ned(plant.v)
    assert v_ned[0] < -0.1  # facing north, nose up: drifts south


def test_positive_frd_roll_rate_is_right_wing_down_and_moves_right():
    plant = _fly([0.3, 0.0, 0.0])
    v_ned = enu_to_ned(plant.v)
    assert v_ned[1] > 0.1  # facing north, rolled right: drifts east


def test_thrust_and_imu_signs():
    # At rest the accelerometer reads -g along FRD z (PX4's convention); that is +g along FLU z.
    assert frd_to_flu([0.0, 0.0, -9.81]) == [0.0, 0.0, 9.81]
    plant = QuadrotorPlant(MODEL, R=quat_ned_frd_to_enu_flu([1, 0, 0, 0]))
    plant.step([0, 0, 0], 2 * HOVER, 0.5)
    assert enu_to_ned(plant.v)[2] < 0  # more thrust than weight: NED down velocity negative
