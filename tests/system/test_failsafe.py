"""The bridge's watchdog and PX4's own offboard-loss failsafe, on the simulated vehicle."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator

import pytest

from schemas.load import load_problem
from schemas.messages import Solution, SolveRequest, Status
from service.bridge import BridgeHandle
from service.processes import endpoint, free_port, free_udp_port, python_cli
from service.sim.vehicle import SimVehicle
from service.solver import Solver
from tests.system.mavsdk_helpers import bridged_vehicle

pytestmark = pytest.mark.timeout(120)
PROBLEM = load_problem("problems/circle.yaml")
TELEMETRY_TIMEOUT_S = 0.3


@contextlib.contextmanager
def flying(
    wrap: Callable[[Callable[[SolveRequest], Solution]], Callable[[SolveRequest], Solution]]
    | None = None,
    *,
    failsafe: str = "hold",
    com_of_loss_t: float = 1.0,
    **bridge_kw: object,
) -> Iterator[tuple[SimVehicle, BridgeHandle, list[Status]]]:
    """The vehicle flying the circle in OFFBOARD through the bridge; both stopped after."""
    solver = Solver(PROBLEM)

    def solve(req: SolveRequest) -> Solution:
        return solver.solve(req.state, req.t)

    statuses: list[Status] = []
    with bridged_vehicle(
        PROBLEM,
        wrap(solve) if wrap else solve,
        vehicle={"com_of_loss_t": com_of_loss_t},
        offboard=True,
        failsafe=failsafe,
        telemetry_timeout_s=TELEMETRY_TIMEOUT_S,
        publish=lambda suffix, msg: statuses.append(msg) if suffix == "status" else None,
        **bridge_kw,
    ) as (veh, handle):
        assert handle.wait_for(lambda s: s.state in ("offboard", "failsafe"), 30), handle.status
        yield veh, handle, statuses


def _wait(pred: Callable[[], bool], timeout: float) -> float | None:
    """Seconds until pred() held, polling at 5 ms, or None."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return time.monotonic() - t0
        time.sleep(0.005)
    return None


@pytest.mark.parametrize("policy", ["hold", "hover"])
def test_telemetry_stopped_triggers_failsafe_within_half_a_second(policy):
    with flying(failsafe=policy) as (veh, handle, statuses):
        time.sleep(1.0)
        assert handle.status.state == "offboard"
        veh.mute_telemetry = True  # estimator output stops; link and acks stay up
        if policy == "hold":
            latency = _wait(lambda: veh.snapshot()["mode"] == "HOLD", 2.0)
        else:
            # Level attitude at hover thrust replaces the plan's body rates at the vehicle.
            latency = _wait(lambda: veh.snapshot()["setpoint_kind"] == "attitude", 2.0)
        print(f"telemetry stopped -> {policy} at the vehicle after {latency} s")
        assert latency is not None and latency <= 0.5
        assert handle.status.state == "failsafe" and handle.status.failsafe == policy
        assert "telemetry stale" in handle.status.reason
        fs = [s for s in statuses if s.state == "failsafe"]
        assert fs and fs[0].failsafe == policy
        if policy == "hover":
            assert veh.snapshot()["mode"] == "OFFBOARD"
            time.sleep(1.0)  # the hover setpoint is flown: it stays up and level
            s = veh.snapshot()
            assert not s["on_ground"] and abs(s["omega"][0]) < 0.2 and abs(s["omega"][1]) < 0.2


def test_solver_failing_triggers_failsafe_after_k_in_a_row():
    calls = {"n": 0}

    def wrap(solve):
        def failing(req: SolveRequest) -> Solution:
            sol = solve(req)
            calls["n"] += 1
            if calls["n"] > 30:
                return sol.model_copy(update={"status": "diverged", "message": "forced"})
            return sol

        return failing

    # at 10 Hz (a 100 ms deadline): at 20 Hz a make test run (Dec 21 03:24, the other worker's
    # tests heavy) missed three 50 ms deadlines before the forced divergence began, a failsafe
    # of its own (test_faults starves the loop on purpose); this test is about the status
    with flying(wrap, rate_hz=10.0) as (veh, handle, _):
        assert handle.wait_for(lambda s: s.state == "failsafe", 10), handle.status
        assert "diverged" in handle.status.reason and "3 in a row" in handle.status.reason
        assert veh.wait_for(lambda s: s["mode"] == "HOLD", 1.0)
        n_at_failsafe = calls["n"]
        time.sleep(0.5)
        # Latched: no more plans are flown, and it does not go back to offboard by itself.
        assert veh.snapshot()["mode"] == "HOLD"
        assert handle.status.state == "failsafe"
        assert calls["n"] <= n_at_failsafe + 1


def test_non_finite_control_triggers_land():
    def wrap(solve):
        def nan_thrust(req: SolveRequest) -> Solution:
            sol = solve(req)
            if req.t > 1.0:
                controls = [dict(u, thrust=[float("nan")]) for u in sol.controls]
                return sol.model_construct(**{**dict(sol), "controls": controls})
            return sol

        return nan_thrust

    with flying(wrap, failsafe="land") as (veh, handle, _):
        assert handle.wait_for(lambda s: s.state == "failsafe", 10), handle.status
        assert "unusable control" in handle.status.reason
        assert veh.wait_for(lambda s: s["mode"] == "LAND", 1.0)


def test_a_constraint_violation_plan_is_flown_and_counted_not_a_failure():
    def wrap(solve):
        def bent(req: SolveRequest) -> Solution:
            sol = solve(req)
            if req.t > 1.0:  # as if a soft constraint were bent: the control is still the best
                return sol.model_construct(**{**dict(sol), "status": "constraint_violation"})
            return sol

        return bent

    with flying(wrap) as (veh, handle, _):
        assert handle.wait_for(lambda s: s.constraint_violations >= 10, 15), handle.status
        assert handle.status.state == "offboard", handle.status
        assert veh.wait_for(lambda s: s["mode"] == "OFFBOARD", 1.0)


def test_slow_solver_misses_deadlines_then_failsafe():
    def wrap(solve):
        def slow(req: SolveRequest) -> Solution:
            if req.t > 1.0:
                time.sleep(0.2)  # four control periods
            return solve(req)

        return slow

    with flying(wrap) as (veh, handle, _):
        assert handle.wait_for(lambda s: s.state == "failsafe", 10), handle.status
        assert "deadline" in handle.status.reason
        assert veh.wait_for(lambda s: s["mode"] == "HOLD", 1.0)


def test_isolated_failures_do_not_trigger_failsafe():
    calls = {"n": 0}

    def wrap(solve):
        def flaky(req: SolveRequest) -> Solution:
            sol = solve(req)
            calls["n"] += 1
            if calls["n"] % 4 == 0:  # every fourth solve fails: never 3 in a row
                return sol.model_copy(update={"status": "diverged"})
            return sol

        return flaky

    with flying(wrap) as (veh, handle, _):
        time.sleep(2.0)
        assert handle.status.state != "failsafe", handle.status
        assert handle.stats.failures >= 5
        assert veh.snapshot()["mode"] == "OFFBOARD"


def test_late_solves_play_back_then_level_then_recover():
    """Solves late for 0.6 s (K raised so no failsafe): the previous plan is played back, then,
    once it is older than plan_max_age_s, the vehicle gets a level attitude instead of rates;
    when solves come back in time, fresh plans fly again."""
    window = {"on": False}

    def wrap(solve):
        def sometimes_slow(req: SolveRequest) -> Solution:
            if window["on"]:
                time.sleep(0.12)  # over the 50 ms deadline
            return solve(req)

        return sometimes_slow

    with flying(wrap, max_failures=100, plan_max_age_s=0.2) as (veh, handle, _):
        time.sleep(1.0)
        assert veh.snapshot()["setpoint_kind"] == "rates"
        before = handle.stats.playback_ticks, handle.stats.attitude_ticks
        window["on"] = True
        leveled = veh.wait_for(lambda s: s["setpoint_kind"] == "attitude", 1.0)
        time.sleep(0.3)
        window["on"] = False
        assert leveled, handle.stats
        s = handle.stats
        assert s.playback_ticks > before[0] and s.attitude_ticks > before[1], s
        assert veh.wait_for(lambda s: s["setpoint_kind"] == "rates", 2.0)
        assert handle.wait_for(lambda s: s.state == "offboard" and s.reason == "", 2.0)
        snap = veh.snapshot()
        assert snap["mode"] == "OFFBOARD" and not snap["on_ground"]
        assert handle.status.playback_ticks > before[0]  # published in the Status too
        print(f"late solves: playback {s.playback_ticks}, attitude {s.attitude_ticks} ticks")


def _serve(port: int, zport: int, log) -> subprocess.Popen:  # noqa: ANN001 - a file
    return subprocess.Popen(
        [
            *python_cli(),
            "serve", "problems/circle.yaml",
            "--listen", endpoint(zport),
            "--mavsdk", f"udpin://127.0.0.1:{port}", "--offboard", "--failsafe", "hold",
        ],
        stdout=subprocess.DEVNULL,
        stderr=log,
        start_new_session=True,
    )  # fmt: skip


@pytest.mark.parametrize("how", ["SIGKILL", pytest.param("SIGTERM", marks=pytest.mark.slow)])
def test_service_process_gone_leaves_vehicle_in_hold(how, tmp_path):
    # A killed bridge leaves its last body rate flying until the vehicle's COM_OF_LOSS_T: at
    # PX4's default 1.0 s this flight ended on the ground in 1 of 6 runs (docs/px4.md advises
    # 0.5 s). SIGTERM is the bridge's own clean stop, which must beat the default 1.0 s.
    loss_t = 0.5 if how == "SIGKILL" else 1.0
    log_path = tmp_path / "serve.log"
    log = log_path.open("w")
    port = free_udp_port()
    veh = SimVehicle.from_problem(
        PROBLEM, target=f"127.0.0.1:{port}", airborne=True, com_of_loss_t=loss_t
    ).start()
    proc = _serve(port, free_port(), log)
    try:
        took_over = veh.wait_for(lambda s: s["mode"] == "OFFBOARD", 60)
        assert took_over, f"service never took over:\n{log_path.read_text()[-3000:]}"
        time.sleep(2.0)
        assert veh.snapshot()["mode"] == "OFFBOARD" and veh.setpoint_rate(1.0) >= 20
        t_kill = time.monotonic()
        os.kill(proc.pid, getattr(signal, how))
        latency = _wait(lambda: veh.snapshot()["mode"] == "HOLD", loss_t + 5.0)
        print(f"service {how} -> vehicle HOLD after {latency} s")
        assert latency is not None
        events = " | ".join(veh.events_since(t_kill))
        if how == "SIGKILL":
            # Nobody left to command anything: the vehicle's own offboard-loss failsafe.
            assert loss_t - 0.1 <= latency <= loss_t + 0.6
            assert "offboard setpoints lost" in events
        else:
            # A clean stop: the bridge commands hold itself, well before the loss timeout.
            assert latency < loss_t
            assert "DO_SET_MODE" in events
        proc.wait(timeout=15)
        time.sleep(2.0)  # and it is not a stale offboard: it holds, in the air
        s = veh.snapshot()
        assert s["mode"] == "HOLD" and s["armed"] and not s["on_ground"], {
            k: s[k] for k in ("mode", "armed", "on_ground", "p", "v")
        }
        # hold settles the climb rate (allow its position loop a few seconds on a busy machine)
        assert _wait(lambda: abs(veh.snapshot()["v"][2]) < 0.3, 6.0) is not None
        assert veh.snapshot()["mode"] == "HOLD"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        log.close()
        veh.stop()
