"""Fault injection on the closed loop of problems/circle.yaml through real MAVSDK (loopback UDP).

The simulated vehicle runs as a `graphmpc sim` subprocess (so it can be starved by SIGSTOP), the
service and the bridge in this process (so the bridge's asyncio loop can be stalled while
MAVSDK's threads keep running), or as a `graphmpc serve --mavsdk` subprocess (stopped whole).
Each fault is bounded. After each: zero hard ground contacts, zero flips (the simulator's
failure detector), and either the flight went on within its tracking bound or a failsafe took
over first. The figures (deadline misses, playback and attitude ticks, failsafes) are printed
as `FAULT ...` lines (`pytest -s`) and recorded in docs/px4.md.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from schemas.load import parse_problem
from schemas.messages import Status
from service.bridge import BridgeHandle, start_bridge
from service.processes import endpoint, free_port, free_udp_port, python_cli, stop_process
from service.server import Service
from service.solver import Solver
from tests.system.mavsdk_helpers import bridged_vehicle
from tests.system.zenoh_helpers import CIRCLE

pytestmark = pytest.mark.timeout(150)
CIRCLE_YAML = CIRCLE.read_text()
TRACK_BOUND_M = 0.8  # distance from the circle at the plan time, while flying plans
CLI = python_cli()
CRASH = re.compile(r"hard ground contact|failure detector|crash")


@dataclass
class Flight:
    sim: subprocess.Popen
    sim_log: Path
    handle: BridgeHandle
    service: Service
    before_stop: list[Status] = field(default_factory=list)  # the status as the test ended

    def sim_text(self) -> str:
        return self.sim_log.read_text(errors="replace")


def _stop(proc: subprocess.Popen) -> None:
    stop_process(proc, resume=True)  # never leave a SIGSTOPped child stopped


@contextlib.contextmanager
def flying(tmp_path: Path) -> Iterator[Flight]:
    """circle.yaml served in this process, its bridge flying a `graphmpc sim` subprocess."""
    port = free_udp_port()
    sim_log = tmp_path / "sim.log"
    with sim_log.open("w") as log:
        sim = subprocess.Popen(
            [*CLI, "sim", "--target", f"127.0.0.1:{port}", "--airborne", "--problem", str(CIRCLE)],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
    problem = parse_problem(CIRCLE_YAML, str(CIRCLE))
    service = handle = None
    flight_before_stop: list[Status] = []
    try:
        service = Service([("circle", problem, CIRCLE_YAML)], listen=[endpoint(free_port())])
        service.start()
        inst = service.instances["circle"]
        handle = start_bridge(
            inst.claim("bridge"),  # as `graphmpc serve --mavsdk` does
            lambda: inst.problem,
            "circle",
            f"udpin://127.0.0.1:{port}",
            offboard=True,
            failsafe="hold",
            publish=service.publisher("circle"),
        )
        assert handle.wait_for(lambda s: s.state in ("offboard", "failsafe"), 40), handle.status
        assert handle.status.state == "offboard", handle.status
        time.sleep(3.0)  # circling, before the fault
        yield Flight(sim, sim_log, handle, service, flight_before_stop)
    finally:
        if handle is not None:
            flight_before_stop.append(handle.status)
            handle.stop()
        time.sleep(1.0)  # the vehicle settles into Hold; its log shows it
        _stop(sim)
        if service is not None:
            service.close()


def _check(flight: Flight, name: str, *, expect_failsafe: bool | None = None) -> dict:
    """The assertions common to every fault, and the figures for docs/px4.md."""
    h = flight.handle
    s, st = flight.before_stop[0], h.stats
    text = flight.sim_text()
    errors = [r.tracking_error_m or 0.0 for r in st.history]
    # none after 1 s where the failsafe latched before (a latched bridge flies no more plans:
    # a fresh clone's 0.8 s loop stall at 03:47 did)
    after = [r.tracking_error_m or 0.0 for r in st.history if r.t > 1.0]
    figures = {
        "state": s.state,
        "failsafe": s.failsafe,
        "reason": s.reason,
        "deadline_misses": st.deadline_misses,
        "failures": st.failures,
        "playback_ticks": st.playback_ticks,
        "attitude_ticks": st.attitude_ticks,
        "failsafes": st.failsafes,
        "max_divergence_m": round(st.max_divergence_m, 3),
        "max_tracking_error_m": round(max(errors), 3),
        "after_first_s": round(max(after), 3) if after else None,
        "sim_behind": text.count("behind real time"),
    }
    print(f"FAULT {name}: {figures}")
    crashes = [line for line in text.splitlines() if CRASH.search(line)]
    assert not crashes, f"{name}: {crashes}"
    # Plans were flown only while within the tracking bound: either the flight went on within
    # it, or a failsafe latched before it was left (a latched bridge flies no more plans).
    assert max(errors) < TRACK_BOUND_M, figures
    last = [line for line in text.splitlines() if line.startswith("[sim]")][-1]
    assert " armed " in last and "HOLD" in last, f"{name}: ended as {last!r}"
    alt = float(re.search(r"p=\([^,]+, [^,]+, ([^)]+)\)", last).group(1))
    assert alt > 0.3, f"{name}: ended at {alt} m: {last!r}"
    if expect_failsafe is not None:
        assert (s.state == "failsafe") is expect_failsafe, figures
    return figures


@pytest.mark.parametrize("stop_s", [pytest.param(0.15, marks=pytest.mark.slow), 1.0])
def test_simulator_starved(tmp_path, stop_s):
    """SIGSTOP of the simulator: its telemetry and physics stop. Shorter than the telemetry
    timeout the flight goes on; longer, the bridge fails safe on stale telemetry."""
    with flying(tmp_path) as f:
        at_fault = f.handle.status
        os.kill(f.sim.pid, signal.SIGSTOP)
        try:
            time.sleep(stop_s)
        finally:
            os.kill(f.sim.pid, signal.SIGCONT)
        time.sleep(4.0)
    long = stop_s > 0.3  # the telemetry timeout; shorter may go either way (recorded)
    figures = _check(f, f"simulator SIGSTOP {stop_s} s", expect_failsafe=True if long else None)
    if long and at_fault.state == "offboard":  # (on a loaded machine a failsafe may come first)
        assert "telemetry stale" in figures["reason"], figures


@pytest.mark.parametrize("stall_s", [pytest.param(0.1, marks=pytest.mark.slow), 0.8])
def test_bridge_loop_stalled(tmp_path, stall_s):
    """The bridge's asyncio loop blocked (GIL released: MAVSDK's threads keep re-sending the
    last setpoint). Short: nothing but a late tick. Long: the guard thread levels the vehicle
    within plan_max_age + one period, and the loop latches the failsafe when it runs again."""
    with flying(tmp_path) as f:
        loop = f.handle._bridge._loop
        assert loop is not None
        at_fault = f.handle.status
        loop.call_soon_threadsafe(time.sleep, stall_s)
        time.sleep(stall_s + 4.0)
    long = stall_s > 0.3  # plan_max_age + a period; shorter may go either way (recorded)
    figures = _check(f, f"bridge loop stalled {stall_s} s", expect_failsafe=True if long else None)
    if long and at_fault.state == "offboard":  # (on a loaded machine a failsafe may come first)
        assert "bridge loop stalled" in figures["reason"], figures


@pytest.mark.slow
def test_cpu_hog(tmp_path):
    """Two busy processes, one per core, for 4 s, while the vehicle circles."""
    with flying(tmp_path) as f:
        hogs = [
            subprocess.Popen([sys.executable, "-c", "import time\nend = time.time() + 4\n"
                              "while time.time() < end: pass"])
            for _ in range(2)
        ]  # fmt: skip
        try:
            for h in hogs:
                h.wait(timeout=20)
        finally:
            for h in hogs:
                _stop(h)
        time.sleep(2.0)
    _check(f, "CPU hog 2 x 4 s")


@pytest.mark.slow  # test_limits.py's heavy swap covers the same path in make test
def test_heavy_swap_mid_flight(tmp_path):
    """A problem that must be compiled afresh (its native kernel is not cached: a new weight)
    and is bigger (two obstacles) swapped in while flying: no deadline missed because of it."""
    sigma = round(random.uniform(0.04, 0.06), 6)
    extra = "  - {name: far, shape: sphere, center: [10.0, 10.0, 5.0], radius: 0.3}\n"
    heavy = CIRCLE_YAML.replace("sigma: 0.05}", f"sigma: {sigma}}}").replace(
        "obstacles:\n", "obstacles:\n" + extra
    )
    assert heavy != CIRCLE_YAML and "far" in heavy
    missed: list[float] = []  # monotonic times of the bridge's deadline warnings

    class Misses(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if "deadline" in record.getMessage():
                missed.append(time.monotonic())

    catcher = Misses()
    logging.getLogger("graphmpc.bridge").addHandler(catcher)
    with flying(tmp_path) as f:
        inst = f.service.instances["circle"]
        misses0 = f.handle.stats.deadline_misses
        at_fault = f.handle.status
        result: dict = {}

        def swap() -> None:
            result["t0"] = t0 = time.monotonic()
            try:
                result["info"] = inst.swap(heavy)
            except Exception as e:  # noqa: BLE001 - reported by the assertion below
                result["error"] = e
            result["t1"] = time.monotonic()
            result["s"] = result["t1"] - t0

        th = threading.Thread(target=swap)
        th.start()
        th.join(90)
        assert not th.is_alive() and "error" not in result, result
        assert "far" in {o.name for o in inst.problem.obstacles}
        time.sleep(2.0)  # flying the swapped problem
        misses = f.handle.stats.deadline_misses - misses0
    logging.getLogger("graphmpc.bridge").removeHandler(catcher)
    during = [round(t - result["t0"], 2) for t in missed if result["t0"] <= t <= result["t1"]]
    after = [round(t - result["t1"], 2) for t in missed if t > result["t1"]]
    print(
        f"FAULT heavy swap: compile+swap {result['s']:.1f} s; deadline misses {misses}: during "
        f"the swap at {during} s, after it at {after} s (warnings; s after its start/end)"
    )
    if at_fault.state != "offboard":
        # Load from elsewhere latched a failsafe before the swap: there was no flight to starve.
        _check(f, "heavy swap (after a failsafe)")
        pytest.skip(f"failsafe before the swap ({at_fault.reason}): machine too loaded")
    _check(f, "heavy swap", expect_failsafe=False)
    # Starving the flight would miss a deadline on every tick of the multi-second compile; a
    # shared 2-core machine can still stall one or two ticks (a full-suite run once missed two,
    # 10 ms apart, 0.15 s before the install), which playback covers: never the third in a row
    # that latches the failsafe (checked above).
    assert misses <= 2, f"{misses} deadline misses during or after the swap"


def test_serve_process_stopped(tmp_path):
    """SIGSTOP of a `graphmpc serve --mavsdk` process for 1.5 s: no setpoint reaches the vehicle
    (MAVSDK is stopped with it), so the vehicle's own offboard-loss failsafe (1 s) takes Hold."""
    port, zport = free_udp_port(), free_port()
    sim_log, serve_log = tmp_path / "sim.log", tmp_path / "serve.log"
    with sim_log.open("w") as log:
        sim = subprocess.Popen(
            [*CLI, "sim", "--target", f"127.0.0.1:{port}", "--airborne"],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    with serve_log.open("w") as log:
        serve = subprocess.Popen(
            [*CLI, "serve", str(CIRCLE), "--listen", endpoint(zport), "--mavsdk",
             f"udpin://127.0.0.1:{port}", "--offboard", "--failsafe", "hold"],
            stdout=subprocess.DEVNULL, stderr=log, stdin=subprocess.DEVNULL,
            start_new_session=True,
        )  # fmt: skip
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and "OFFBOARD" not in sim_log.read_text():
            time.sleep(0.2)
        assert "OFFBOARD" in sim_log.read_text(), serve_log.read_text()[-2000:]
        time.sleep(3.0)
        os.kill(serve.pid, signal.SIGSTOP)
        try:
            time.sleep(1.5)
        finally:
            os.kill(serve.pid, signal.SIGCONT)
        time.sleep(3.0)
    finally:
        _stop(serve)
        time.sleep(1.0)
        _stop(sim)
    text = sim_log.read_text()
    print(f"FAULT serve SIGSTOP 1.5 s: {[x for x in text.splitlines() if 'lost' in x]}")
    assert not [line for line in text.splitlines() if CRASH.search(line)], text[-3000:]
    assert "offboard setpoints lost" in text, text[-3000:]
    last = [line for line in text.splitlines() if line.startswith("[sim]")][-1]
    assert " armed " in last and "HOLD" in last, last


# slow tier: its solver runs in the pytest worker beside the vehicle's physics thread, and with
# the other worker busy it met late solves before the stall in 3 of 8 fresh-clone runs (Dec 20);
# make test keeps the guard's levelling through test_bridge_loop_stalled[0.8]
@pytest.mark.slow
def test_guard_levels_the_vehicle_while_the_loop_is_still_stalled():
    """With the vehicle in this process (its thread runs while the loop sleeps), what reaches
    it during a 2.5 s loop stall: the level attitude, sent by the guard 0.3 s in, not the last
    body rate repeated by MAVSDK; Hold, commanded by the guard itself 1 s later, still during
    the stall; and the failsafe latched, with its reason, once the loop runs again."""
    problem = parse_problem(CIRCLE_YAML, str(CIRCLE))
    solver = Solver(problem)
    stall_s = 2.5
    # max_failures 20: late solves are not what this test is about, and the solver runs in
    # this process beside the vehicle's physics thread: with the suite's other worker busy it
    # missed its 50 ms deadline three times in a row before the stall (two fresh-clone runs,
    # Dec 20 18:52 and 19:02), which is the late-solve tests' business (test_failsafe.py)
    with bridged_vehicle(
        problem,
        lambda r: solver.solve(r.state, r.t),
        offboard=True,
        failsafe="hold",
        max_failures=20,
    ) as (veh, handle):
        assert handle.wait_for(lambda s: s.state in ("offboard", "failsafe"), 30), handle.status
        time.sleep(1.5)
        assert handle.status.state == "offboard", handle.status
        assert veh.snapshot()["setpoint_kind"] == "rates"
        t0 = time.monotonic()
        handle._bridge._loop.call_soon_threadsafe(time.sleep, stall_s)
        leveled = veh.wait_for(lambda s: s["setpoint_kind"] == "attitude", 1.2)
        t_level = time.monotonic() - t0
        s = veh.snapshot()
        assert leveled and s["mode"] == "OFFBOARD" and not s["on_ground"]
        held = veh.wait_for(lambda s: s["mode"] == "HOLD", stall_s - 0.2 - (time.monotonic() - t0))
        t_hold = time.monotonic() - t0
        print(
            f"FAULT guard: {stall_s} s loop stall: level attitude at the vehicle after "
            f"{t_level:.2f} s, Hold after {t_hold:.2f} s (loop still stalled)"
        )
        assert held and t_hold < stall_s
        # The loop wakes up, sees the guard's report and latches the failsafe.
        assert handle.wait_for(lambda s: s.state == "failsafe", 5), handle.status
        assert "bridge loop stalled" in handle.status.reason
        time.sleep(1.0)
        s = veh.snapshot()
        assert s["mode"] == "HOLD" and s["armed"] and not s["on_ground"]
