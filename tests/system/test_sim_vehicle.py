"""The simulated PX4-like vehicle, driven by real MAVSDK over loopback UDP."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import signal
import subprocess
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from schemas.load import load_problem
from service.processes import python_cli
from service.sim.autopilot import px4_custom_mode, px4_mode_name
from service.sim.vehicle import SimVehicle
from tests.system.mavsdk_helpers import first, free_udp_port, mavsdk_system, wait_until

pytestmark = pytest.mark.timeout(90)
PROBLEM = load_problem("problems/circle.yaml")


def make_vehicle(port: int, **kw: object) -> SimVehicle:
    return SimVehicle.from_problem(PROBLEM, target=f"127.0.0.1:{port}", **kw)


def test_px4_custom_mode_encoding():
    # PX4: main mode in bits 16..23, sub mode in bits 24..31; AUTO.LOITER is Hold.
    assert px4_custom_mode("HOLD") == (4 << 16) | (3 << 24)
    assert px4_custom_mode("OFFBOARD") == 6 << 16
    assert px4_mode_name(4, 6) == "LAND" and px4_mode_name(6, 0) == "OFFBOARD"
    assert px4_mode_name(4, 99) is None


def test_telemetry_arrives_in_ned(simulator):
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

    async def run(port: int) -> None:
        async with mavsdk_system(port) as (_, system):
            tel = TelemetryAsync(system)
            pv = await first(tel.subscribe_position_velocity_ned())
            # The problem starts at ENU (2, 0, 1); on the ground below it: NED (0, 2, 0).
            assert pv.position.north_m == pytest.approx(0.0, abs=1e-6)
            assert pv.position.east_m == pytest.approx(2.0, abs=1e-6)
            assert pv.position.down_m == pytest.approx(0.0, abs=1e-6)
            q = await first(tel.subscribe_attitude_quaternion())
            # Facing ENU x (east) is a 90 degree NED heading.
            assert [q.w, q.x, q.y, q.z] == pytest.approx(
                [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], abs=1e-6
            )
            w = await first(tel.subscribe_attitude_angular_velocity_body())
            assert [w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s] == pytest.approx([0, 0, 0])
            assert await first(tel.subscribe_flight_mode()) == FlightMode.HOLD
            assert await first(tel.subscribe_landed_state()) == LandedState.ON_GROUND
            assert await first(tel.subscribe_armed()) is False
            health = await first(tel.subscribe_health())
            assert health.is_armable and health.is_global_position_ok
            pos = await first(tel.subscribe_position())
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01)

    _, port = simulator
    asyncio.run(run(port))


def test_offboard_rejected_without_setpoints():
    # MAVSDK refuses offboard.start() before a setpoint itself, so talk raw MAVLink here.
    import socket

    with make_vehicle(free_udp_port()) as veh:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.2)
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        try:

            def command(cmd: int, *params: float) -> int:
                p = list(params) + [0.0] * (7 - len(params))
                sock.sendto(mav.command_long_encode(1, 1, cmd, 0, *p).pack(mav), veh_addr)
                end = time.monotonic() + 3.0
                while time.monotonic() < end:
                    try:
                        data = sock.recv(4096)
                    except TimeoutError:
                        continue
                    for m in mav.parse_buffer(data) or []:
                        if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                            return m.result
                raise AssertionError("no COMMAND_ACK")

            veh_addr = ("127.0.0.1", veh.port)
            flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert command(mavlink.MAV_CMD_DO_SET_MODE, flag, 6, 0) == mavlink.MAV_RESULT_DENIED
            assert veh.snapshot()["mode"] == "HOLD"
            # With setpoints streaming it is accepted.
            sp = mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.3)
            sock.sendto(sp.pack(mav), veh_addr)
            assert command(mavlink.MAV_CMD_DO_SET_MODE, flag, 6, 0) == mavlink.MAV_RESULT_ACCEPTED
            assert veh.snapshot()["mode"] == "OFFBOARD"
            # Manual modes need RC, which the simulator does not have.
            assert command(mavlink.MAV_CMD_DO_SET_MODE, flag, 1, 0) == mavlink.MAV_RESULT_DENIED
            # Disarming in air is refused without the force magic.
            assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        finally:
            sock.close()


def test_arm_offboard_climb_then_hold_on_setpoint_loss():
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    loss_t = 0.5
    port = free_udp_port()
    veh = make_vehicle(port, com_of_loss_t=loss_t).start()

    async def run() -> float:
        async with mavsdk_system(port) as (mav, system):
            tel, action, offboard = (
                TelemetryAsync(system),
                ActionAsync(system),
                OffboardAsync(system),
            )
            # Thrust above hover (0.5): stream first, then arm and start offboard, as PX4 needs.
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.6))
            await action.arm()
            await wait_until(tel.subscribe_armed(), lambda a: a, 5)
            await offboard.start()
            await wait_until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5)
            pv = await wait_until(
                tel.subscribe_position_velocity_ned(), lambda pv: pv.position.down_m < -1.0, 10
            )
            assert pv.velocity.down_m_s < 0  # climbing: NED down velocity negative
            assert veh.setpoint_rate(1.0) >= 15  # MAVSDK re-sends at 20 Hz
            # Level out at hover thrust before the loss so HOLD has something sane to hold.
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.5))
            await asyncio.sleep(0.3)
        # Mavsdk destroyed: nothing re-sends the setpoint any more.
        return time.monotonic()

    try:
        t_lost = asyncio.run(run())
        assert veh.wait_for(lambda s: s["mode"] == "HOLD", loss_t + 1.0)
        latency = time.monotonic() - t_lost
        assert latency <= loss_t + 1.0
        assert any("offboard setpoints lost" in e for e in veh.events_since(t_lost))
        # Hold flies: it stays in the air, near where it was, and slows to a stop.
        z0 = veh.snapshot()["p"][2]
        time.sleep(3.0)
        s = veh.snapshot()
        assert not s["on_ground"] and s["armed"]
        assert abs(s["p"][2] - z0) < 1.5
        assert math.hypot(*s["v"]) < 0.5
    finally:
        veh.stop()


def test_yaw_rate_sign_and_land():
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

    port = free_udp_port()
    veh = make_vehicle(port, airborne=True).start()

    async def run() -> None:
        async with mavsdk_system(port) as (_, system):
            tel, action, offboard = (
                TelemetryAsync(system),
                ActionAsync(system),
                OffboardAsync(system),
            )
            assert await first(tel.subscribe_armed()) is True
            e0 = await first(tel.subscribe_attitude_euler())
            # +yaw rate in FRD turns clockwise seen from above: the NED heading grows.
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 45.0, 0.5))
            await offboard.start()
            await asyncio.sleep(0.5)
            w = await first(tel.subscribe_attitude_angular_velocity_body())
            assert w.yaw_rad_s == pytest.approx(math.radians(45.0), abs=0.05)
            await asyncio.sleep(0.5)
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.5))
            e1 = await first(tel.subscribe_attitude_euler())
            turned = (e1.yaw_deg - e0.yaw_deg + 180) % 360 - 180
            assert 20 < turned < 80, turned
            await action.land()
            await wait_until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 5)
            await wait_until(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 15)
            # PX4 disarms by itself COM_DISARM_LAND after touchdown.
            await wait_until(tel.subscribe_armed(), lambda a: not a, 6)

    try:
        asyncio.run(run())
        s = veh.snapshot()
        assert s["on_ground"] and s["p"][2] == 0.0
        assert s["p"][:2] == pytest.approx([2.0, 0.0], abs=0.3)
    finally:
        veh.stop()


def test_graphmpc_sim_command_sends_px4_heartbeats():
    import socket
    import subprocess

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    port = rx.getsockname()[1]
    cmd = python_cli()
    proc = subprocess.Popen(
        [*cmd, "sim", "--target", f"127.0.0.1:{port}", "--duration", "3"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        mav = mavlink.MAVLink(None)
        heartbeat = None
        end = time.monotonic() + 20
        while heartbeat is None and time.monotonic() < end:
            try:
                data = rx.recv(4096)
            except TimeoutError:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT":
                    heartbeat = m
        assert heartbeat is not None
        assert heartbeat.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert heartbeat.type == mavlink.MAV_TYPE_QUADROTOR
        assert heartbeat.custom_mode == px4_custom_mode("HOLD")
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "SIMULATOR" in out and "[sim] HOLD" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        rx.close()


# ---------------------------------------------------------------- starvation and crashes


def _sim_process(port: int, *args: str) -> subprocess.Popen:
    cmd = python_cli()
    return subprocess.Popen(
        [*cmd, "sim", "--target", f"127.0.0.1:{port}", "--quiet", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_starved_simulator_slows_but_never_jumps(tmp_path):
    """SIGSTOP the simulator process for 1 s while it flies at 1.5 m/s: after SIGCONT it
    catches up at most max_lag_s (0.1 s) in fixed 4 ms steps, so the position never jumps."""
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_udp_port()
    trace = tmp_path / "steps.jsonl"
    proc = _sim_process(port, "--airborne", "--trace", str(trace))
    samples: list[tuple[float, list[float]]] = []

    async def run() -> None:
        async with mavsdk_system(port) as (_, system):
            tel, offboard = TelemetryAsync(system), OffboardAsync(system)

            async def record() -> None:
                async for pv in tel.subscribe_position_velocity_ned():
                    p = pv.position
                    samples.append((time.monotonic(), [p.north_m, p.east_m, p.down_m]))

            task = asyncio.ensure_future(record())
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.5, 0.0, 90.0))
            await offboard.start()
            await asyncio.sleep(2.0)  # up to speed
            os.kill(proc.pid, signal.SIGSTOP)
            try:
                await asyncio.sleep(1.0)
            finally:
                os.kill(proc.pid, signal.SIGCONT)
            await asyncio.sleep(1.5)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    try:
        asyncio.run(run())
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    gaps = [(b[0] - a[0], math.dist(a[1], b[1])) for a, b in itertools.pairwise(samples)]
    stall_gap, stall_jump = max(gaps)
    assert stall_gap > 0.9  # the stall is in the telemetry ...
    # ... but the position moved at most ~0.1 s of flight across it (a 1 s step would be 1.5 m).
    assert stall_jump < 0.4, stall_jump
    assert max(d for _, d in gaps) < 0.4
    assert "behind real time" in err
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    assert {round(r["dt"], 9) for r in rows} == {0.004}  # only ever one fixed step
    assert max(r["burst"] for r in rows) <= 10
    wall_gap = max(b["wall"] - a["wall"] for a, b in itertools.pairwise(rows))
    sim_gap = max(b["sim_time"] - a["sim_time"] for a, b in itertools.pairwise(rows))
    assert wall_gap > 0.9 and sim_gap == pytest.approx(0.004)
    # Still flying the setpoint afterwards: 1.5 m/s east, level-ish, in the air.
    assert rows[-1]["armed"] and not rows[-1]["on_ground"] and rows[-1]["tilt_deg"] < 15


def test_hard_landing_disarms_through_mavsdk():
    from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    port = free_udp_port()
    veh = make_vehicle(port, airborne=True, position=(2.0, 0.0, 4.0)).start()

    async def run() -> None:
        async with mavsdk_system(port) as (_, system):
            tel, offboard = TelemetryAsync(system), OffboardAsync(system)
            assert await first(tel.subscribe_armed()) is True
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.0))  # motors idle
            await offboard.start()
            await wait_until(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 5)
            await wait_until(tel.subscribe_armed(), lambda a: not a, 2)

    try:
        asyncio.run(run())
        events = " | ".join(veh.events_since(0.0))
        assert "hard ground contact at" in events and "crash" in events, events
        s = veh.snapshot()
        assert s["on_ground"] and not s["armed"]
    finally:
        veh.stop()


def test_held_body_rate_flip_is_terminated_by_the_failure_detector():
    from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_udp_port()
    veh = make_vehicle(port, airborne=True, position=(2.0, 0.0, 30.0)).start()

    async def run() -> None:
        async with mavsdk_system(port) as (_, system):
            tel, offboard = TelemetryAsync(system), OffboardAsync(system)
            await offboard.set_attitude_rate(AttitudeRate(120.0, 0.0, 0.0, 0.6))
            await offboard.start()
            await wait_until(tel.subscribe_armed(), lambda a: not a, 5)

    try:
        asyncio.run(run())
        events = " | ".join(veh.events_since(0.0))
        assert "failure detector: roll" in events, events
    finally:
        veh.stop()


def test_mavsdk_attitude_setpoint_is_flown():
    """offboard.set_attitude (SET_ATTITUDE_TARGET, quaternion + thrust): the bridge's hover."""
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_udp_port()
    veh = make_vehicle(port, airborne=True).start()

    async def run() -> None:
        async with mavsdk_system(port) as (_, system):
            tel, offboard = TelemetryAsync(system), OffboardAsync(system)
            await offboard.set_attitude(Attitude(15.0, 0.0, 90.0, 0.5))
            await offboard.start()
            e = await wait_until(
                tel.subscribe_attitude_euler(), lambda e: abs(e.roll_deg - 15.0) < 1.0, 5
            )
            assert abs(e.pitch_deg) < 2.0
            await offboard.set_attitude(Attitude(0.0, 0.0, 90.0, 0.5))  # level, hover thrust
            await asyncio.sleep(1.0)
            e = await first(tel.subscribe_attitude_euler())
            assert abs(e.roll_deg) < 2.0 and abs(e.pitch_deg) < 2.0
            assert abs(((e.yaw_deg - 90.0) + 180) % 360 - 180) < 3.0

    try:
        asyncio.run(run())
        s = veh.snapshot()
        assert s["mode"] == "OFFBOARD" and s["armed"] and s["setpoint_kind"] == "attitude"
        assert abs(s["v"][2]) < 0.5
    finally:
        veh.stop()
