"""The simulator's fixed-step clock, ground contact and PX4-like land/failure detectors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.problem import QuadrotorModel
from service.rotations import euler_to_matrix
from service.sim.params import Params
from service.sim.physics import (
    HARD_CONTACT_SPEED,
    HOP_S,
    FailureDetector,
    LandDetector,
    StepClock,
    step_plant,
)
from service.sim.plant import QuadrotorPlant

MODEL = QuadrotorModel(type="quadrotor", mass=1.0, drag=[0.3, 0.3, 0.2], hover_thrust=0.5)
DT = 0.004
FD = Params().values


def run_clock(clock: StepClock, wakeups: list[float]) -> list[int]:
    return [clock.due(t) for t in wakeups]


def test_clock_on_time_gives_one_step_per_period():
    clock = StepClock(DT, 0.0)
    steps = run_clock(clock, [k * DT + 1e-6 for k in range(100)])
    assert steps == [1] * 100
    assert clock.slipped_s == 0.0 and clock.slips == 0


def test_clock_never_due_early():
    clock = StepClock(DT, 1.0)
    assert clock.due(0.999) == 0
    assert clock.until_next(0.999) == pytest.approx(0.001)


@pytest.mark.parametrize("late", [0.01, 0.03, 0.09])
def test_short_stall_is_caught_up_in_bounded_bursts_of_fixed_steps(late):
    clock = StepClock(DT, 0.0, max_substeps=10, max_lag_s=0.1)
    now = late
    bursts = []
    while (n := clock.due(now)) > 0:
        bursts.append(n)
    # Everything due is integrated, at most 10 steps per wake-up, nothing dropped.
    assert max(bursts) <= 10
    assert sum(bursts) == int(late / DT) + 1
    assert clock.slipped_s == 0.0
    assert clock.lag(now) < DT


@pytest.mark.parametrize("stall", [0.5, 1.5, 10.0])
def test_long_stall_slows_the_simulation_instead_of_fast_forwarding(stall):
    clock = StepClock(DT, 0.0, max_substeps=10, max_lag_s=0.1)
    total = 0
    while (n := clock.due(stall)) > 0:
        total += n
    # Only max_lag_s of the stall is simulated after it; the rest is skipped and counted.
    assert 0.1 - 1e-9 <= total * DT <= 0.1 + DT + 1e-9
    assert clock.slipped_s == pytest.approx(stall - 0.1, abs=DT)
    assert clock.slips == 1


def test_clock_rejects_nonsense():
    with pytest.raises(ValueError, match="dt > 0"):
        StepClock(0.0, 0.0)
    with pytest.raises(ValueError, match="max_lag_s"):
        StepClock(DT, 0.0, max_lag_s=DT / 2)


def airborne(z: float = 1.0, v=(0.0, 0.0, 0.0), R=None) -> QuadrotorPlant:
    return QuadrotorPlant(MODEL, R=R, p=[0.0, 0.0, z], v=list(v), rate_time_constant=0.02)


def test_step_plant_touchdown_reports_speed_and_rests_level():
    plant = airborne(0.01, v=(1.0, 0.0, -5.0), R=euler_to_matrix(0.2, -0.1, 0.7))
    on_ground, contact = step_plant(plant, False, np.zeros(3), 0.0, DT)
    assert on_ground
    assert contact.touchdown_speed == pytest.approx(math.hypot(1.0, 5.0), rel=0.02)
    assert plant.p[2] == 0.0 and np.all(plant.v == 0.0)
    assert plant.R[2, 2] == pytest.approx(1.0)  # level on its legs, yaw kept
    assert math.atan2(plant.R[1, 0], plant.R[0, 0]) == pytest.approx(0.7)


def test_step_plant_lifts_off_only_above_weight():
    plant = QuadrotorPlant(MODEL, p=[0.0, 0.0, 0.0])
    weight = MODEL.mass * MODEL.gravity
    on_ground, contact = step_plant(plant, True, np.zeros(3), weight, DT)
    assert on_ground and not contact.liftoff and plant.p[2] == 0.0
    on_ground, contact = step_plant(plant, True, np.zeros(3), 1.5 * weight, DT)
    assert not on_ground and contact.liftoff and plant.p[2] > 0.0


def test_step_plant_takes_exactly_one_fixed_step():
    plant = airborne(5.0)
    t0 = plant.t
    step_plant(plant, False, np.zeros(3), 0.0, DT)
    assert plant.t - t0 == pytest.approx(DT)
    # Free fall for one step from rest: v = -g dt (drag is second order here).
    assert plant.v[2] == pytest.approx(-MODEL.gravity * DT, rel=1e-3)


def test_land_detector_disarms_after_landing_not_on_the_pad():
    det = LandDetector()
    # Armed on the pad, never flown: never disarmed by the land detector.
    assert not any(det.update(True, 0.1, 2.0) for _ in range(100))
    # Fly, then land: disarm after COM_DISARM_LAND seconds on the ground.
    for _ in range(10):
        det.update(False, 0.1, 2.0)
    results = [det.update(True, 0.1, 2.0) for _ in range(25)]
    assert results.index(True) == 19  # the 20th 0.1 s on the ground reaches 2.0 s


def test_land_detector_ignores_bounces_but_a_real_takeoff_restarts():
    det = LandDetector()
    for _ in range(10):
        det.update(False, 0.1, 2.0)
    for _ in range(15):
        assert not det.update(True, 0.1, 2.0)
    # A bounce shorter than HOP_S does not restart the count ...
    det.update(False, HOP_S / 2, 2.0)
    assert [det.update(True, 0.1, 2.0) for _ in range(5)][-1]
    # ... a takeoff does.
    det.update(False, HOP_S + 0.1, 2.0)
    assert not det.update(True, 0.1, 2.0)
    assert not det.update(True, 0.1, 0.0)  # COM_DISARM_LAND 0 disables auto-disarm


def test_failure_detector_trips_after_the_trigger_time_only():
    det = FailureDetector()
    tilted = euler_to_matrix(math.radians(70.0), 0.0, 0.0)
    results = [det.update(tilted, 0.05, FD) for _ in range(8)]
    # FD_FAIL_R_TTRI 0.3 s: the 7th 50 ms step is past it.
    assert results[:6] == [None] * 6
    assert results[6] is not None and "roll 70 deg > FD_FAIL_R 60" in results[6]


@pytest.mark.parametrize(
    ("roll", "pitch", "trips"),
    [(0, 0, False), (55, 0, False), (0, 55, False), (0, 65, True), (180, 0, True)],
)
def test_failure_detector_limits(roll, pitch, trips):
    det = FailureDetector()
    R = euler_to_matrix(math.radians(roll), math.radians(pitch), 0.3)
    result = None
    for _ in range(20):
        result = det.update(R, 0.05, FD) or result
    assert (result is not None) == trips


def test_failure_detector_resets_when_the_attitude_recovers():
    det = FailureDetector()
    tilted, level = euler_to_matrix(1.2, 0.0, 0.0), np.eye(3)
    for _ in range(5):
        assert det.update(tilted, 0.05, FD) is None
    det.update(level, 0.05, FD)
    for _ in range(5):
        assert det.update(tilted, 0.05, FD) is None


def test_hard_contact_threshold_is_above_a_landing():
    # PX4 lands at MPC_LAND_SPEED (0.7 m/s); a crash is several times that.
    assert Params().values["MPC_LAND_SPEED"] < HARD_CONTACT_SPEED
