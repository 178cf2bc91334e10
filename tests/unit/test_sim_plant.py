"""The simulator's plants integrate eq. (24) and Euler's equations correctly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.load import load_problem
from schemas.problem import QuadrotorModel, RigidBodyAttitudeModel, UniversalModel
from service.manifolds import exp_so3, log_so3
from service.rotations import (
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_quat,
    quat_multiply,
    quat_to_matrix,
)
from service.sim.plant import AttitudePlant, QuadrotorPlant, UniversalPlant, make_plant

MODEL = QuadrotorModel(type="quadrotor", mass=1.2, drag=[0.3, 0.3, 0.2], gravity=9.81)


def test_quaternion_round_trip_and_product():
    rng = np.random.default_rng(1)
    for _ in range(50):
        R = exp_so3(rng.normal(size=3) * 2)
        q = matrix_to_quat(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(quat_to_matrix(q), R, atol=1e-12)
        R2 = exp_so3(rng.normal(size=3))
        assert np.allclose(quat_to_matrix(quat_multiply(q, matrix_to_quat(R2))), R @ R2)
        assert np.allclose(exp_so3(log_so3(R)), R, atol=1e-9)
    r, p, y = 0.3, -0.4, 2.5
    assert np.allclose(matrix_to_euler(euler_to_matrix(r, p, y)), (r, p, y))


def test_quaternion_conjugate_normalise_and_tilt():
    from service.rotations import orthonormalize, quat_conjugate, quat_normalize, tilt_of

    q = np.array(matrix_to_quat(exp_so3(np.array([0.4, -0.2, 1.1]))))
    assert np.allclose(quat_multiply(q, quat_conjugate(q)), [1, 0, 0, 0], atol=1e-12)
    assert np.allclose(quat_normalize(3.0 * q), q)
    for bad in ([0, 0, 0, 0], [np.nan, 0, 0, 1], [1, 0, 0]):
        with pytest.raises(ValueError, match="quaternion"):
            quat_normalize(bad)
    with pytest.raises(ValueError, match="quaternion"):
        QuadrotorPlant(MODEL, R=[0.0, 0.0, 0.0, 0.0])
    R = exp_so3(np.array([0.3, 0.2, -0.5]))
    assert np.allclose(orthonormalize(R + 1e-3 * np.ones((3, 3))), R, atol=2e-3)
    assert tilt_of(euler_to_matrix(0.3, 0.0, 1.0)) == pytest.approx(0.3)
    assert tilt_of(euler_to_matrix(math.pi, 0.0, 0.0)) == pytest.approx(math.pi)


def test_hover_thrust_holds_altitude():
    plant = QuadrotorPlant(MODEL, p=[1.0, 2.0, 3.0])
    for _ in range(500):
        plant.step([0, 0, 0], MODEL.mass * MODEL.gravity, 0.01)
    assert np.allclose(plant.p, [1.0, 2.0, 3.0], atol=1e-9)
    assert np.allclose(plant.v, 0.0, atol=1e-9)


def test_free_fall_without_drag():
    model = QuadrotorModel(type="quadrotor", mass=1.0)
    plant = QuadrotorPlant(model, p=[0, 0, 10.0], v=[1.0, 0, 0])
    t = 1.0
    for _ in range(100):
        plant.step([0, 0, 0], 0.0, t / 100)
    assert plant.p[2] == pytest.approx(10.0 - 0.5 * 9.81 * t * t, abs=1e-9)
    assert plant.v[2] == pytest.approx(-9.81 * t, abs=1e-9)
    assert plant.p[0] == pytest.approx(1.0, abs=1e-12)


def test_thrust_above_hover_climbs():
    plant = QuadrotorPlant(MODEL)
    for _ in range(100):
        plant.step([0, 0, 0], 1.2 * MODEL.mass * MODEL.gravity, 0.01)
    assert plant.p[2] > 0.5 and plant.v[2] > 0


def test_constant_yaw_rate_integrates_to_angle():
    plant = QuadrotorPlant(MODEL)
    rate = 0.7
    for _ in range(200):
        plant.step([0, 0, rate], MODEL.mass * MODEL.gravity, 0.01)
    _, _, yaw = matrix_to_euler(plant.R)
    assert yaw == pytest.approx(rate * 2.0, abs=1e-6)
    q = plant.state()["R"]
    assert q == pytest.approx([math.cos(0.7), 0, 0, math.sin(0.7)], abs=1e-6)
    assert np.allclose(plant.p, 0, atol=1e-9)


def test_roll_rate_sign_tilts_thrust_towards_minus_y():
    # Positive roll about body x (FLU) tips body z towards world -y: thrust pushes -y.
    plant = QuadrotorPlant(MODEL)
    plant.step([0.5, 0, 0], MODEL.mass * MODEL.gravity, 0.2)
    for _ in range(50):
        plant.step([0, 0, 0], MODEL.mass * MODEL.gravity, 0.01)
    assert plant.v[1] < -0.1


def test_drag_slows_the_vehicle():
    plant = QuadrotorPlant(MODEL, v=[3.0, 0.0, 0.0])
    speeds = []
    for _ in range(5):
        for _ in range(20):
            plant.step([0, 0, 0], MODEL.mass * MODEL.gravity, 0.01)
        speeds.append(plant.v[0])
    assert all(b < a for a, b in zip(speeds, speeds[1:], strict=False))
    # Linear drag: v(t) = v0 exp(-d t / m).
    assert speeds[-1] == pytest.approx(3.0 * math.exp(-0.3 * 1.0 / 1.2), rel=1e-6)
    nodrag = QuadrotorPlant(QuadrotorModel(type="quadrotor", mass=1.2), v=[3.0, 0, 0])
    nodrag.step([0, 0, 0], 1.2 * 9.81, 1.0, substeps=100)
    assert nodrag.v[0] == pytest.approx(3.0)


def test_drag_acts_in_body_frame():
    # Yawed by 90 degrees, a world-x velocity meets the body-y drag coefficient.
    model = QuadrotorModel(type="quadrotor", mass=1.0, drag=[0.0, 0.5, 0.0])
    plant = QuadrotorPlant(model, R=[math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    plant.v = np.array([2.0, 0.0, 0.0])
    plant.step([0, 0, 0], 9.81, 1.0, substeps=100)
    assert plant.v[0] == pytest.approx(2.0 * math.exp(-0.5), rel=1e-6)


def test_wind_pushes_through_drag():
    plant = QuadrotorPlant(MODEL, wind=[0.0, 2.0, 0.0])
    for _ in range(100):
        plant.step([0, 0, 0], MODEL.mass * MODEL.gravity, 0.01)
    assert plant.v[1] > 0.3


def test_rate_loop_lags_the_command():
    plant = QuadrotorPlant(MODEL, rate_time_constant=0.05)
    plant.step([0, 0, 1.0], MODEL.mass * MODEL.gravity, 0.05, substeps=20)
    assert plant.omega[2] == pytest.approx(1 - math.exp(-1), rel=1e-4)
    kin = QuadrotorPlant(MODEL)
    kin.step([0, 0, 1.0], MODEL.mass * MODEL.gravity, 0.05)
    assert kin.omega[2] == 1.0


def test_noise_is_seeded():
    a = QuadrotorPlant(MODEL, noise_std=0.5, seed=3)
    b = QuadrotorPlant(MODEL, noise_std=0.5, seed=3)
    for _ in range(10):
        a.step([0, 0, 0], 11.772, 0.01)
        b.step([0, 0, 0], 11.772, 0.01)
    assert np.array_equal(a.p, b.p) and np.linalg.norm(a.v) > 0


def test_state_round_trip():
    plant = QuadrotorPlant(MODEL, R=exp_so3([0.1, -0.2, 0.3]), p=[1, 2, 3], v=[0.1, 0.2, 0.3])
    s = plant.state()
    assert set(s) == {"R", "p", "v"}
    again = QuadrotorPlant.from_state(MODEL, s)
    assert np.allclose(again.R, plant.R) and np.allclose(again.p, plant.p)
    assert np.allclose(again.v, plant.v)


def test_rotation_stays_orthonormal():
    plant = QuadrotorPlant(MODEL)
    for _ in range(1000):
        plant.step([2.0, -1.5, 3.0], 12.0, 0.01, substeps=1)
    assert np.allclose(plant.R.T @ plant.R, np.eye(3), atol=1e-12)
    assert np.linalg.det(plant.R) == pytest.approx(1.0)


def test_attitude_plant_conserves_angular_momentum():
    model = RigidBodyAttitudeModel(type="rigid_body_attitude", inertia=[1.0, 2.0, 3.0])
    plant = AttitudePlant(model, omega=[0.3, 1.0, 0.2])
    J = np.array(model.inertia)
    L0 = np.linalg.norm(J * plant.omega)
    E0 = 0.5 * np.sum(J * plant.omega**2)
    h_world0 = plant.R @ (J * plant.omega)
    for _ in range(1000):
        plant.step([0, 0, 0], 0.01)
    assert np.linalg.norm(J * plant.omega) == pytest.approx(L0, rel=1e-6)
    assert 0.5 * np.sum(J * plant.omega**2) == pytest.approx(E0, rel=1e-6)
    assert np.allclose(plant.R @ (J * plant.omega), h_world0, atol=1e-5)
    # It did tumble (the intermediate axis is unstable), so the check had something to conserve.
    assert not np.allclose(plant.omega, [0.3, 1.0, 0.2], atol=0.05)


def test_attitude_plant_torque_spins_up():
    model = RigidBodyAttitudeModel(type="rigid_body_attitude", inertia=[2.0, 2.0, 2.0])
    plant = AttitudePlant(model)
    plant.step([0, 0, 1.0], 1.0, substeps=50)
    assert plant.omega[2] == pytest.approx(0.5)
    assert matrix_to_euler(plant.R)[2] == pytest.approx(0.25, abs=1e-9)
    assert set(plant.state()) == {"R", "omega"}


def test_make_plant_for_each_model():
    problem = load_problem("problems/circle.yaml")
    plant = make_plant(problem)
    assert isinstance(plant, QuadrotorPlant)
    assert plant.state()["p"] == problem.initial_state["p"]
    uni = problem.model_copy(
        update={"model": UniversalModel(type="universal"), "controls": problem.controls}
    )
    up = make_plant(uni)
    assert isinstance(up, UniversalPlant)
    up.step([0, 0, 0], [0, 0, 9.81], 0.5)
    # Specific force g along body z cancels gravity; the initial velocity carries it along y.
    assert up.p == pytest.approx([2.0, 0.75, 1.0])
