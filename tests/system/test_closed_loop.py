"""Closed loop: the real Solver on problems/circle.yaml flies the simulated vehicle through the
MAVSDK bridge (real MAVSDK, loopback UDP) for 10 s of the circle, as `graphmpc run` wires it: the
instance's claimed solve, and its preparation of each next tick (real-time iteration)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from schemas.load import load_problem
from schemas.messages import Setpoint, Status
from service.bridge import start_bridge
from service.reference import ReferenceTrajectory
from service.server.instance import Instance
from service.sim.vehicle import SimVehicle
from tests.system.mavsdk_helpers import free_udp_port

pytestmark = pytest.mark.timeout(120)

FLIGHT_S = 10.0
RMSE_BOUND_M = 0.35  # position vs the circle, after the first second (it starts at rest)
CLEARANCE_BOUND_M = 0.05  # distance to the ball's surface; the CBF margin is 0.2 m


def test_circle_closed_loop_through_mavsdk():
    problem = load_problem("problems/circle.yaml")
    with open("problems/circle.yaml") as f:
        inst = Instance("circle", problem, f.read())
    ref = ReferenceTrajectory(problem)
    ball = problem.obstacles[0]
    port = free_udp_port()
    published: list[tuple[str, object]] = []
    veh = SimVehicle.from_problem(problem, target=f"127.0.0.1:{port}", airborne=True).start()

    handle = start_bridge(
        inst.claim("bridge"),
        problem,
        "circle",
        f"udpin://127.0.0.1:{port}",
        offboard=True,
        failsafe="hold",
        publish=lambda suffix, msg: published.append((suffix, msg)),
        # This test is about tracking; the watchdog's defaults (0.3 s, 3) are tested in
        # test_failsafe.py. The shared 2-core test machine stalls this process for ~0.3 s at
        # times, which the defaults rightly treat as a failure (a fresh-clone run, Dec 21 01:12,
        # saw six 50 ms deadlines missed in a row while the simulator fell behind real time).
        telemetry_timeout_s=0.6,
        max_failures=12,
        prepare=inst.prepare,
    )
    truth: list[tuple[float, np.ndarray]] = []
    try:
        assert handle.wait_for(lambda s: s.state == "offboard", 30), handle.status
        assert veh.snapshot()["mode"] == "OFFBOARD"
        t_start = time.monotonic()
        while time.monotonic() - t_start < FLIGHT_S:
            truth.append((time.monotonic(), np.array(veh.snapshot()["p"])))
            time.sleep(0.02)
            assert handle.status.state == "offboard", handle.status
        msg_rate = veh.setpoint_rate(FLIGHT_S - 1.0)
        new_rate = veh.setpoint_rate(FLIGHT_S - 1.0, distinct=True)
    finally:
        handle.stop()
        end_mode = veh.snapshot()["mode"]
        veh.stop()

    hist = list(handle.stats.history)
    assert hist, "no ticks recorded"
    t0 = hist[-1].wall - hist[-1].t  # monotonic time of plan t = 0
    errors, clearances = [], []
    for wall, p in truth:
        t = wall - t0
        clearances.append(float(np.linalg.norm(p - np.array(ball.center))) - ball.radius)
        if t >= 1.0:
            errors.append(float(np.linalg.norm(p - ref.kinematics(t).p)))
    rmse = math.sqrt(float(np.mean(np.square(errors))))
    print(
        f"closed loop: rmse {rmse:.3f} m, min clearance {min(clearances):.3f} m, "
        f"setpoints {msg_rate:.1f}/s ({new_rate:.1f}/s distinct), "
        f"max divergence from the plan {handle.stats.max_divergence_m:.3f} m, "
        f"deadline misses {handle.stats.deadline_misses}, playback {handle.stats.playback_ticks}, "
        f"prepared solves {handle.stats.prepared_solves}/{handle.stats.solves_ok}"
    )
    assert len(errors) > 0.8 * (FLIGHT_S - 1.0) / 0.05
    assert rmse < RMSE_BOUND_M
    assert min(clearances) > CLEARANCE_BOUND_M
    # It really went round: the circle's far side (x = -2) was reached.
    assert min(p[0] for _, p in truth) < -1.5
    assert all(0.4 < p[2] < 1.6 for _, p in truth)
    # Setpoints: >= 20 Hz at the vehicle, and nearly every tick a new one (20 Hz control rate).
    assert msg_rate >= 20.0
    assert new_rate >= 0.8 * problem.rate_hz()  # 2 shared cores: allow for scheduling jitter
    # What was sent was published, and the stop left the vehicle in its own Hold.
    setpoints = [m for s, m in published if s == "setpoint"]
    statuses = [m for s, m in published if s == "status"]
    assert all(isinstance(m, Setpoint) for m in setpoints) and len(setpoints) > 150
    assert all(isinstance(m, Status) for m in statuses)
    assert {"offboard", "stopped"} <= {m.state for m in statuses}
    assert handle.status.state == "stopped" and handle.status.failsafe == "hold"
    assert end_mode == "HOLD"
    # The divergence watch measured something and stayed inside its 1 m default.
    assert 0.0 < handle.stats.max_divergence_m < 1.0
    # Never a control outside the problem's bounds (soft bounds can be bent: it is clipped).
    lim = math.degrees(3.0) + 1e-6
    thrust_max = 25.0 / (problem.model.mass * problem.model.gravity) * problem.model.hover_thrust
    for m in setpoints:
        rates = (m.roll_rate_deg_s, m.pitch_rate_deg_s, m.yaw_rate_deg_s)
        assert all(abs(r) <= lim for r in rates) and m.thrust <= thrust_max + 1e-9, m
    assert handle.status.projected == sum(m.projected for m in setpoints)
    # Ticks on the plan clock's grid (t_k = k / 20 Hz), and the solves were prepared: the
    # 0.05 s period is one step of the plan. A tick the loaded machine delays by more than half
    # a period lands off its prepared time and is solved plainly, so not every one is.
    assert all(abs(r.t * problem.rate_hz() - round(r.t * problem.rate_hz())) < 1e-9 for r in hist)
    stats = handle.stats
    assert stats.prepares >= stats.prepared_solves > 0.5 * stats.solves_ok, stats
    assert handle.status.prepared_solves == stats.prepared_solves
    assert handle.status.prepare_ms > 0.0
    assert max(m.prepared_solves for m in statuses) > 0
