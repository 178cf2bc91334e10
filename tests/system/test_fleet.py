"""A fleet over Zenoh (docs/fleet.md): vehicles that avoid each other through the plans they
publish; a neighbour whose plans are NaN is ignored, counted and flown around, and dropped once
its liveliness token is gone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from clients import Client
from schemas.keys import PLAN, key
from schemas.load import load_problem
from service.processes import endpoint, finish, free_port, python_cli

pytestmark = pytest.mark.timeout(120)
A, B = "problems/fleet/rover_a.yaml", "problems/fleet/rover_b.yaml"


def _fleet(summary: Path, *extra: str) -> subprocess.Popen:
    # rover a and b swap opposite corners of the 4-rover scenario head-on; they pass the
    # centre at ~6.2 s (simulated), run 6x faster than real time
    cmd = [*python_cli(), "run", A, B, "--duration", "6.6", "--speed", "6", "--no-dashboard"]
    cmd += ["--listen", endpoint(free_port()), "--summary", str(summary), *extra]
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


def test_two_rovers_keep_apart_only_when_they_hear_each_other(tmp_path: Path) -> None:
    heard, deaf = tmp_path / "heard.json", tmp_path / "deaf.json"
    procs = [_fleet(heard), _fleet(deaf, "--no-neighbours")]  # both at once: one wall budget
    results = [finish(p, 90) for p in procs]
    for code, out, err in results:
        assert code == 0, err[-3000:]
        assert "fleet stopped at t = 6.6 s" in out, out
    spec = load_problem(A).neighbours
    assert spec is not None
    with_them, without = json.loads(heard.read_text()), json.loads(deaf.read_text())
    # hearing each other: the goal of issue 25, 2 r + margin - 0.05 m
    assert with_them["min_distance_m"] >= spec.safe_distance - 0.05, with_them
    assert with_them["contacts"] == 0
    for name in with_them["vehicles"]:
        assert with_them["neighbours"][name]["accepted"] > 0  # it did hear the other
    # not hearing each other, the same problems pass through each other's bodies
    assert without["min_distance_m"] < spec.radius + spec.own_radius, without
    assert without["contacts"] >= 1
    assert all(v["accepted"] == 0 for v in without["neighbours"].values())


# slow: three more processes (a router and two workers) for ~10 s of the suite's wall, beside
# real-time bridge tests on the other worker; `make test-all` runs it
@pytest.mark.slow
def test_a_fleet_over_two_worker_processes_hears_across_them(tmp_path: Path) -> None:
    """--processes 2: rover a in one worker, b in the other, both clients of the run's router;
    4 s of real time (before they meet at ~6.2 s): each hears the other's plans across the
    processes, the workers' rounds share one time 0, and the run is measured from their traces."""
    summary = tmp_path / "fleet.json"
    cmd = [*python_cli(), "run", A, B, "--duration", "4", "--processes", "2", "--no-dashboard"]
    cmd += ["--listen", endpoint(free_port()), "--summary", str(summary)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    code, out, err = finish(proc, 90)
    assert code == 0, err[-3000:]
    assert "over 2 processes" in out and "fleet stopped at t = 4.0 s" in out, out
    got = json.loads(summary.read_text())
    assert got["ticks"] >= 39 and got["vehicles"] == ["fleet_rover_a", "fleet_rover_b"]
    for name in got["vehicles"]:
        heard = got["neighbours"][name]
        assert heard["accepted"] >= 30 and heard["rejected"] == {}, heard  # the other's plans
        # on one machine's clock across the processes: put to acceptance, then to first use
        assert heard["delivery_ms_median"] is not None and heard["delivery_ms_median"] < 100
        assert heard["publish_to_use_ms_median"] is not None
        assert heard["plan_age_s_max"] <= 0.2 + 1e-9  # the workers' plan times agree
        assert got["solves"][name]["status"].get("ok", 0) >= 35
    assert got["failsafes"] == {"fleet_rover_a": 0, "fleet_rover_b": 0}
    # apart at the start (6 m diagonal), closing as the lines say: the positions were joined
    assert 1.0 < got["min_distance_m"] < 8.5


def test_processes_are_refused_where_they_cannot_run() -> None:
    from service.fleet.processes import refusal

    assert "--speed must be 1" in refusal(4, 2, 6.0, False)
    assert "2 to the number of vehicles (4)" in refusal(4, 5, 1.0, False)
    assert "--mavlink" in refusal(4, 2, 1.0, True)
    assert refusal(4, 2, 1.0, False) is None


# slow: 6.4-8.5 s alone but 9.6-10.8 s beside another test (four services, 120 rounds of four
# solves); the fast variant with hard barriers is the two-rover swap above
@pytest.mark.slow
def test_four_rovers_swap_corners_with_hard_barriers(tmp_path: Path) -> None:
    # issue 25's goal on the shipped scenario: the four through the centre at once, hard
    # neighbour barriers (and hard control bounds), 6x real time; measured at real time and 6x:
    # 0.705-0.754 m, every rover within 0.3 m of its goal at 11.7 s (docs/fleet.md)
    files = [f"problems/fleet/rover_{n}.yaml" for n in "abcd"]
    summary = tmp_path / "four.json"
    cmd = [*python_cli(), "run", *files, "--duration", "12", "--speed", "6", "--no-dashboard"]
    cmd += ["--listen", endpoint(free_port()), "--summary", str(summary)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    code, out, err = finish(proc, 90)
    assert code == 0, err[-3000:]
    spec = load_problem(files[0]).neighbours
    assert spec is not None and spec.hard
    fleet = json.loads(summary.read_text())
    what = {k: v for k, v in fleet.items() if k != "trace"}
    assert fleet["min_distance_m"] >= spec.safe_distance - 0.05, what
    assert fleet["contacts"] == 0
    late = {n: t for n, t in fleet["arrived_t"].items() if t is None or t > 12.0}
    assert not late, late  # every rover within 0.3 m of its goal by 12 s
    assert set(fleet["failsafes"].values()) == {0}  # every tick's solve was flown
    for name, solves in fleet["solves"].items():
        assert set(solves["status"]) <= {"ok", "constraint_violation"}, solves
        assert solves["max_dynamics_defect"] < 0.05, solves  # plans a rover can drive
        hood = fleet["neighbours"][name]
        # a plan that came out of a constraint_violation tick can lean on a control bound by
        # more than speed_bound allows: refused as implausible (measured: 0-1 per run)
        assert hood["accepted"] > 0 and sum(hood["rejected"].values()) <= 3, hood


def test_a_neighbour_publishing_nan_is_ignored_avoided_then_dropped() -> None:
    from schemas.load import parse_problem
    from service.server import Service
    from service.sim.inprocess import InProcessVehicle

    a_text, b_text = Path(A).read_text(), Path(B).read_text()
    a, b = parse_problem(a_text, A), parse_problem(b_text, B)
    here = endpoint(free_port())
    # unique instance names: parallel tests never hear each other's rovers
    tag = f"{os.getpid()}_{time.monotonic_ns() % 10**6}"
    name_a, name_b = f"fleet_rover_a_{tag}", f"fleet_rover_b_{tag}"
    svc_a = Service([(name_a, a, a_text)], listen=[here]).start()
    svc_b = Service([(name_b, b, b_text)], listen=[], connect=[here]).start()
    try:
        inst = svc_a.instances[name_a]
        hood = inst.neighbours
        assert hood is not None and hood.matches(name_b)
        vehicle = InProcessVehicle(a, inst.claim("sim"), instance=name_a)
        # b stands 1.2 m ahead on a's line: one good plan, then only NaN ones
        x0, yaw = np.array(a.initial_state["pose"][:2]), a.initial_state["pose"][2]
        ahead = (x0 + 1.2 * np.array([np.cos(yaw), np.sin(yaw)])).tolist()
        good = {"t": 0.0, "status": "ok", "states": [{"pose": [*ahead, 0.0]}] * 21}
        put = svc_b.session.put  # type: ignore[union-attr]
        deadline = time.monotonic() + 10.0
        while name_b not in hood.plans() and time.monotonic() < deadline:
            put(key(name_b, PLAN), json.dumps(good))  # until b's ProblemInfo was read
            time.sleep(0.05)
        assert name_b in hood.plans(), "rover a never heard rover b"
        nearest = np.inf  # while the last good plan is believed (its first stale_after s)
        moved = 0.0  # the farthest it got from its start
        stale_after = a.neighbours.stale_after  # type: ignore[union-attr]
        for k in range(25):
            bad = {"t": 0.1 * k, "status": "ok", "states": [{"pose": [np.nan, 0.0, 0.0]}] * 21}
            put(key(name_b, PLAN), json.dumps(bad))  # Python writes the NaN literal
            time.sleep(0.02)
            believed = vehicle.sim_time <= stale_after
            vehicle.tick()
            moved = max(moved, float(np.linalg.norm(vehicle.plant.position() - x0)))
            if believed:
                p = vehicle.plant.position()
                nearest = min(nearest, float(np.linalg.norm(p - np.array(ahead))))
        assert hood.rejected["non_finite"] >= 10, hood.rejected
        # and a client anywhere on the network reads the same counts (graphmpc/@v1/a/neighbours)
        with Client(here, timeout=10) as client:
            report = client.get_neighbours(name_a)
        assert report.listening and report.rejected == dict(hood.rejected)
        assert report.accepted == hood.accepted and report.t == pytest.approx(
            vehicle.sim_time - vehicle.period
        )
        (b_heard,) = report.neighbours
        assert (b_heard.instance, b_heard.t_plan, b_heard.slot) == (name_b, 0.0, 0)
        assert b_heard.stale and b_heard.alive  # 2.4 s old, beyond stale_after; still alive
        assert vehicle.failures == 0 and vehicle.solves_ok == 25  # it kept flying
        assert hood.plans()[name_b].t == 0.0  # the last good plan is what it avoids
        # Past stale_after the plan's disc grows at speed_bound (1.5 m/s) over the horizon, faster
        # than the rover can back away (0.3 m/s): the hard barrier is infeasible, and where the
        # plan goes then (backing off, closest 0.81 m to b's last position, or turning about to
        # leave at 1 m/s, closest 0.53 m) turned on 3e-15 of the plant's SE(2) retraction (Dec 21
        # 04:40): not asserted. While the plan is believed, the barrier holds.
        assert nearest >= a.neighbours.safe_distance - 0.05, nearest  # type: ignore[union-attr]
        # and it did move (where it ends is the infeasible phase's: at -O0 on Dec 21's code it
        # backed off to 0.07 m from its start, 0.17 m on the code before: the last bits of a solve)
        assert moved > 0.1, moved
        # b's service goes away (its liveliness token with it): dropped after drop_after
        svc_b.close()
        gone = time.monotonic()
        while name_b in hood.plans() and time.monotonic() - gone < 5.0:
            time.sleep(0.05)
        waited = time.monotonic() - gone
        assert name_b not in hood.plans()
        assert waited >= a.neighbours.drop_after - 0.2, waited  # type: ignore[union-attr]
        assert hood.windows(3.0, 0.1, 21) == [None] * a.neighbours.slots  # type: ignore[union-attr]
        with Client(here, timeout=10) as client:
            assert client.get_neighbours(name_a).neighbours == []  # dropped: not reported
    finally:
        svc_b.close()
        svc_a.close()


def test_every_instance_of_one_service_hears_its_neighbours() -> None:
    """Service.start made only its last instance listen (a loop variable of the loop before)."""
    from schemas.load import parse_problem
    from service.server import Service

    tag = f"{os.getpid()}_{time.monotonic_ns() % 10**6}"
    names = [f"fleet_rover_a_{tag}", f"fleet_rover_b_{tag}"]
    texts = [Path(A).read_text(), Path(B).read_text()]
    problems = [(n, parse_problem(t, f), t) for n, t, f in zip(names, texts, (A, B), strict=True)]
    with Service(problems, listen=[endpoint(free_port())]) as svc:
        hoods = [svc.instances[n].neighbours for n in names]
        plan = {"t": 0.0, "status": "ok", "states": [{"pose": [0.0, 0.0, 0.0]}] * 21}
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            for n in names:
                svc.session.put(key(n, PLAN), json.dumps(plan))  # type: ignore[union-attr]
            pairs = zip(hoods, names[::-1], strict=True)
            if all(h is not None and other in h.plans() for h, other in pairs):
                break
            time.sleep(0.05)
        heard = [sorted(h.plans()) if h is not None else None for h in hoods]
        assert heard == [[names[1]], [names[0]]], heard


def test_a_neighbour_killed_mid_flight_is_dropped_and_the_rover_flies_on() -> None:
    from schemas.load import parse_problem
    from service.server import Service
    from service.sim.inprocess import InProcessVehicle
    from tests.system.zenoh_helpers import serve

    a_text = Path(A).read_text()
    a = parse_problem(a_text, A)
    spec = a.neighbours
    assert spec is not None
    port_a = free_port()
    svc_a = Service([("fleet_rover_a", a, a_text)], listen=[endpoint(port_a)]).start()
    try:
        inst = svc_a.instances["fleet_rover_a"]
        hood = inst.neighbours
        assert hood is not None
        vehicle = InProcessVehicle(a, inst.claim("sim"), instance="fleet_rover_a")
        # rover b in its own process, which solves each state put and publishes its plan
        with serve(B, "--listen", endpoint(free_port()), "--connect", endpoint(port_a)) as b:
            b_state = json.dumps({"state": parse_problem(Path(B).read_text()).initial_state})
            deadline = time.monotonic() + 20.0
            while "fleet_rover_b" not in hood.plans() and time.monotonic() < deadline:
                svc_a.session.put(key("fleet_rover_b", "state"), b_state)  # type: ignore[union-attr]
                time.sleep(0.1)
            assert "fleet_rover_b" in hood.plans(), hood.rejected
            os.kill(b.pid, signal.SIGKILL)  # no goodbye: its token goes with its connection
            killed = time.monotonic()
            while "fleet_rover_b" in hood.plans() and time.monotonic() - killed < 10.0:
                vehicle.tick()  # flying on meanwhile, b's last plan stale and growing
                time.sleep(0.05)
            assert "fleet_rover_b" not in hood.plans()
            assert time.monotonic() - killed >= spec.drop_after - 0.2
        for _ in range(5):
            vehicle.tick()
        assert vehicle.ticks >= 10 and vehicle.failures == 0
        assert hood.windows(vehicle.sim_time, 0.1, 21) == [None] * spec.slots
    finally:
        svc_a.close()


def test_the_dashboard_reads_the_fleets_clearances_from_its_plans() -> None:
    from schemas.load import parse_problem
    from schemas.messages import SolveRequest
    from service.server import Service
    from web.feed import Feed
    from web.fleet import FleetClearances

    here = endpoint(free_port())
    services = []
    try:
        for i, path in enumerate((A, B)):
            text = Path(path).read_text()
            p = parse_problem(text, path)
            svc = Service([(p.name, p, text)], listen=[] if i else [here], connect=[here] * i)
            services.append(svc.start())
        feed = Feed(here)
        feed.open()
        try:
            fleet = FleetClearances(feed)
            deadline = time.monotonic() + 15.0
            while len(fleet.positions()) < 2 and time.monotonic() < deadline:
                for svc in services:  # a solve publishes a plan, as a flying vehicle's does
                    inst = next(iter(svc.instances.values()))
                    reply = inst.solve(SolveRequest(state=inst.problem.initial_state, t=0.0))
                    svc.publish(inst.name, "plan", inst.plan(reply))
                fleet.refresh()
                time.sleep(0.1)
            a, b = (np.array(load_problem(f).initial_state["pose"][:2]) for f in (A, B))
            line = fleet.line("fleet_rover_a")
            assert line == f"**fleet** nearest: `fleet_rover_b` {np.linalg.norm(a - b):.2f} m"
            # the scene draws the others: b's plan, from its first state on, on the ground
            paths = fleet.paths("fleet_rover_a")
            assert list(paths) == ["fleet_rover_b"]
            path = paths["fleet_rover_b"]
            assert path.shape == (load_problem(B).horizon.steps + 1, 3)
            np.testing.assert_allclose(path[0], [*b, 0.0], atol=1e-6)
            assert np.all(path[:, 2] == 0.0) and np.linalg.norm(path[-1] - path[0]) > 0.05
        finally:
            feed.close()
    finally:
        for svc in reversed(services):
            svc.close()


def test_a_swap_to_a_problem_with_neighbours_starts_hearing_them() -> None:
    from schemas.load import parse_problem
    from schemas.messages import SolveRequest
    from service.server import Service

    here = endpoint(free_port())
    rover = Path("problems/rover.yaml").read_text()  # no neighbours (a kernel the suite shares)
    b_text = Path(B).read_text()
    b = parse_problem(b_text, B)
    svc = Service([("swapped", parse_problem(rover, "rover.yaml"), rover)], listen=[here])
    svc_b = Service([(b.name, b, b_text)], listen=[], connect=[here])
    try:
        svc.start()
        svc_b.start()
        inst = svc.instances["swapped"]
        assert inst.neighbours is None
        inst.swap(Path(A).read_text())
        hood = inst.neighbours
        assert hood is not None and hood.matches("fleet_rover_b")
        inst_b = svc_b.instances[b.name]
        deadline = time.monotonic() + 15.0
        while "fleet_rover_b" not in hood.plans() and time.monotonic() < deadline:
            reply = inst_b.solve(SolveRequest(state=b.initial_state, t=0.0))
            svc_b.publish(b.name, "plan", inst_b.plan(reply))
            time.sleep(0.1)
        assert "fleet_rover_b" in hood.plans(), hood.rejected
    finally:
        svc_b.close()
        svc.close()


def test_in_secure_mode_only_services_plans_are_believed(tmp_path: Path) -> None:
    from schemas.load import parse_problem
    from schemas.session import open_session, zenoh_config
    from service.commands.certs import make_certs
    from service.server import Service

    make_certs(tmp_path)
    here = endpoint(free_port(), "tls")
    a_text, b_text = Path(A).read_text(), Path(B).read_text()
    a, b = parse_problem(a_text, A), parse_problem(b_text, B)
    svc_a = Service([(a.name, a, a_text)], listen=[here], secure=tmp_path)
    svc_b = Service([(b.name, b, b_text)], listen=[], connect=[here], secure=tmp_path)
    planner = None
    try:
        svc_a.start()
        svc_b.start()
        hood = svc_a.instances[a.name].neighbours
        assert hood is not None
        planner = open_session(
            zenoh_config(mode="client", listen=[], connect=[here], secure=tmp_path, role="planner")
        )
        # its link works: it reads a problem (a viewer's right)
        got = [r.ok for r in planner.get(key(a.name, "problem"), timeout=5.0)]
        assert any(r is not None for r in got)
        fake = json.dumps({"t": 0.0, "status": "ok", "states": [{"pose": [0.0, 0.0, 0.0]}] * 21})
        for _ in range(15):  # a planner may stream states and solve, not publish plans
            planner.put(key(b.name, PLAN), fake)
            time.sleep(0.1)
        assert b.name not in hood.plans() and hood.needs_shape() == [] and not hood.accepted
        deadline = time.monotonic() + 10.0  # the same bytes from a service are heard
        while b.name not in hood.plans() and time.monotonic() < deadline:
            svc_b.session.put(key(b.name, PLAN), fake)  # type: ignore[union-attr]
            time.sleep(0.1)
        assert b.name in hood.plans()
    finally:
        if planner is not None:
            planner.close()
        svc_b.close()
        svc_a.close()


@pytest.mark.slow
def test_across_two_routers_the_rovers_hear_each_other_and_keep_apart(tmp_path: Path) -> None:
    # rover a is a client of one router, rover b of the other: every plan crosses both
    summary = tmp_path / "routers.json"
    code, out, err = finish(_fleet(summary, "--routers", "2"), 90)
    assert code == 0, err[-3000:]
    assert "2 routers" in out, out
    got = json.loads(summary.read_text())
    spec = load_problem(A).neighbours
    assert spec is not None
    assert got["min_distance_m"] >= spec.safe_distance - 0.05, got
    assert got["contacts"] == 0
    assert all(v["accepted"] > 0 for v in got["neighbours"].values()), got["neighbours"]


def test_two_rovers_over_mavlink_keep_apart_through_their_bridges(tmp_path: Path) -> None:
    """`--mavlink`: each rover a `graphmpc run` process of its own (its MAVLink ground simulator,
    MAVSDK bridge in offboard and service), real time, the bridges' plan clocks on one time 0,
    avoiding the other through its plans (0.77 m; deaf to each other 0.50 m and a contact)."""
    summary = tmp_path / "mavlink.json"
    cmd = [*python_cli(), "run", A, B, "--mavlink", "--duration", "7.5", "--no-dashboard"]
    cmd += ["--listen", endpoint(free_port()), "--summary", str(summary)]
    # the bridges' watchdogs at 1 s, handed to each vehicle's run: on the 03:26 fresh clone the
    # pair was closest at 2.5 s, not at the meeting, beside the other worker's tests; most
    # likely a bridge held (a stopped rover, the other's barrier growing around its stale plan:
    # that run's failsafe counts were not asserted, they are now). The watchdogs' defaults keep
    # their tests in test_failsafe and test_faults
    cmd += ["--telemetry-timeout", "1.0", "--plan-max-age", "1.0"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    code, out, err = finish(proc, 90)
    assert code == 0, err[-3000:]
    assert "over MAVLink, a process each" in out, out
    spec = load_problem(A).neighbours
    assert spec is not None
    fleet = json.loads(summary.read_text())
    what = {k: v for k, v in fleet.items() if k != "trace"}
    assert fleet["min_distance_m"] >= spec.safe_distance - 0.05, what
    assert fleet["contacts"] == 0, what
    assert fleet["failsafes"] == {name: 0 for name in fleet["vehicles"]}, what
    # closest at the meeting (~6.1 s: the two started together), then on to the end (the grid
    # of plan time ends within a control period of 7.5 s)
    assert 5.5 < fleet["min_t"] < 6.8 and fleet["t"] > 7.3, what
    for name in fleet["vehicles"]:
        assert fleet["neighbours"][name]["accepted"] > 0, what  # it heard the other's plans
        assert fleet["failsafes"][name] == 0, what
        assert fleet["goal_error_m"][name] < 4.0, what  # more than half way (8.5 m at the start)
