"""The bridge's conversions and its pilot-switch mode, against the simulated vehicle."""

from __future__ import annotations

import math
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from schemas.load import load_problem
from schemas.messages import Plan
from service.bridge import attitude_rate_setpoint, start_bridge, thrust_to_normalised
from service.solver import Solver
from tests.system.mavsdk_helpers import bridged_vehicle, free_udp_port

pytestmark = pytest.mark.timeout(90)
PROBLEM = load_problem("problems/circle.yaml")


def test_thrust_normalisation_through_hover_thrust():
    assert thrust_to_normalised(9.81, 1.0, 9.81, 0.5) == pytest.approx(0.5)
    assert thrust_to_normalised(9.81 * 1.5, 1.0, 9.81, 0.4) == pytest.approx(0.6)
    assert thrust_to_normalised(100.0, 1.0, 9.81, 0.5) == 1.0
    assert thrust_to_normalised(-1.0, 1.0, 9.81, 0.5) == 0.0
    with pytest.raises(ValueError):
        thrust_to_normalised(math.nan, 1.0, 9.81, 0.5)


def test_control_becomes_frd_degrees():
    rates, thrust = attitude_rate_setpoint(
        {"omega": [0.1, 0.2, 0.3], "thrust": [9.81]}, 1.0, 9.81, 0.5
    )
    # FLU -> FRD negates y and z: a left (FLU +z) yaw is a negative PX4 yaw rate.
    assert rates == pytest.approx([math.degrees(0.1), -math.degrees(0.2), -math.degrees(0.3)])
    assert thrust == pytest.approx(0.5)
    _, t_uni = attitude_rate_setpoint({"omega": [0, 0, 0], "acc": [0.3, 0, 9.81 * 2]}, 1, 9.81, 0.5)
    assert t_uni == 1.0
    with pytest.raises(ValueError):
        attitude_rate_setpoint({"omega": [0, math.inf, 0], "thrust": [9.8]}, 1, 9.81, 0.5)


def test_without_offboard_it_streams_until_the_pilot_switches():
    solver = Solver(PROBLEM)
    published: list[tuple[str, object]] = []
    with (
        bridged_vehicle(
            PROBLEM,
            lambda req: solver.solve(req.state, req.t),
            offboard=False,
            publish=lambda suffix, msg: published.append((suffix, msg)),
            prepare=solver.prepare,
            # This test is about the pilot's switch; a CPU-starved CI host can hold the loop for
            # 0.3 s right after it, which the stall guard (tested in test_faults) rightly flags,
            # or before it (0.38 s without a setpoint, Dec 21 01:36), which the watchdog does
            # (its defaults tested in test_failsafe)
            plan_max_age_s=1.0,
            telemetry_timeout_s=1.0,
            # and in a loaded suite the whole test process stalled for up to a second (4 ticks
            # in 1 s; 3 late solves in a row right after the switch; a mode command not taken
            # within 3 s: four of five runs on Dec 21, none alone or beside CPU burners), whose
            # failsafe on late solves test_failsafe tests
            max_failures=10,
        ) as (veh, handle),
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs,
    ):
        assert handle.wait_for(lambda s: s.state == "streaming", 30), handle.status
        sent0 = handle.stats.setpoints_sent
        time.sleep(2.0)
        # Setpoints flow, but nobody switched: the vehicle keeps its own Hold, the clock waits.
        assert veh.snapshot()["mode"] == "HOLD" and veh.snapshot()["armed"]
        assert veh.setpoint_rate(1.0) >= 20
        ticks = [(round(r.t, 2), round(r.solve_ms, 1), r.status) for r in handle.stats.history]
        assert handle.stats.setpoints_sent - sent0 >= 25, (handle.stats, ticks[:12])  # of 40
        assert handle.status.t == 0.0
        assert handle.stats.prepares == 0  # no plan clock yet: no grid time to prepare for
        # The pilot (e.g. QGroundControl) switches to offboard.
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        cmd = mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, flag, 6, 0, 0, 0, 0, 0)
        # sent again until it is taken, as a ground station repeats an unacknowledged command
        for _ in range(6):
            gcs.sendto(cmd.pack(mav), ("127.0.0.1", veh.port))
            if veh.wait_for(lambda s: s["mode"] == "OFFBOARD", 0.5):
                break
        assert veh.snapshot()["mode"] == "OFFBOARD"
        assert handle.wait_for(lambda s: s.state == "offboard" and s.t > 1.0, 5), (
            handle.status,
            [(round(r.t, 2), round(r.solve_ms, 1), r.status) for r in handle.stats.history][-15:],
        )
        assert veh.snapshot()["mode"] == "OFFBOARD"
        # The clock started at the switch: its ticks are on the grid and prepared from then on.
        assert handle.wait_for(lambda s: s.prepared_solves >= 5, 5), handle.stats
        assert all(abs(r.t * 20 - round(r.t * 20)) < 1e-9 for r in handle.stats.history)
    plans = [m for s, m in published if s == "plan"]
    assert plans and isinstance(plans[-1], Plan) and plans[-1].instance == "circle"
    assert Plan.model_validate_json(plans[-1].model_dump_json()).seq == plans[-1].seq


def test_stop_while_no_vehicle_answers():
    handle = start_bridge(
        lambda req: (_ for _ in ()).throw(AssertionError("no solve without a vehicle")),
        PROBLEM,
        "circle",
        f"udpin://127.0.0.1:{free_udp_port()}",
        offboard=True,
    )
    time.sleep(0.5)
    assert handle.status.state == "starting"
    t0 = time.monotonic()
    handle.stop()
    assert time.monotonic() - t0 < 5.0
    assert not handle.running and handle.status.state == "stopped"


def test_bad_arguments_are_refused():
    solve = lambda req: None  # noqa: E731
    with pytest.raises(ValueError):
        start_bridge(solve, PROBLEM, "x", "udpin://127.0.0.1:1", offboard=True, failsafe="pray")
    with pytest.raises(ValueError):
        start_bridge(solve, PROBLEM, "x", "udpin://127.0.0.1:1", offboard=True, rate_hz=5000)


def test_a_model_px4_cannot_fly_is_refused_before_anything_starts():
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "problems/rover.yaml"]
        + ["--mavsdk", "udpin://127.0.0.1:14998", "--listen", "tcp/127.0.0.1:7499"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "no px4 mapping" in out.stderr and "controls v, w" in out.stderr
    assert "add a `px4:` block" in out.stderr and "graphmpc run FILE" in out.stderr
    assert "Traceback" not in out.stderr
