"""service/fleet/neighbours.py: a neighbour's plan read, checked, and made this horizon's moving
obstacle (interpolation, staleness, plausibility, liveliness), without processes."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from schemas.fleet import Neighbours
from service.fleet.neighbours import (
    BadPlanError,
    Neighbourhood,
    Shape,
    _position_at,
    check_plausible,
    read_plan,
    window,
)

SPEC = Neighbours(
    instances=["rover_*", "boat"],
    slots=2,
    radius=0.3,
    margin=0.1,
    alpha=2.0,
    sigma=0.02,
    stale_after=0.5,
    speed_bound=1.5,
    drop_after=1.0,
)
SE2 = Shape("pose", "SE2", 0.1)


def plan_json(t: float, xs: list[float], y: float = 0.0, status: str = "ok") -> str:
    """A Plan's JSON (the fields a neighbour reads, and one it ignores) along x at height y."""
    states = [{"pose": [x, y, 0.0]} for x in xs]
    return json.dumps({"t": t, "status": status, "states": states, "residuals": {}})


def test_plan_positions_and_times_from_its_own_stamps() -> None:
    plan = read_plan("rover_b", plan_json(2.0, [0.0, 0.1, 0.2]), SE2, 2)
    assert plan.times.tolist() == pytest.approx([2.0, 2.1, 2.2])
    assert plan.positions.tolist() == [[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]]
    # an SE3 neighbour seen in 2-D: its x, y; an R2 one seen in 3-D: z = 0
    se3 = json.dumps({"t": 0, "status": "ok", "states": [{"T": [1, 0, 0, 0, 1, 2, 3]}] * 2})
    assert read_plan("uav", se3, Shape("T", "SE3", 0.05), 2).positions[0].tolist() == [1, 2]
    r2 = json.dumps({"t": 0, "status": "ok", "states": [{"p": [1, 2]}] * 2})
    assert read_plan("cart", r2, Shape("p", "R2", 0.05), 3).positions[0].tolist() == [1, 2, 0]


def test_window_interpolates_at_this_horizons_times() -> None:
    # the neighbour planned 1 m/s along x from t = 2.0 in steps of 0.1 s; this vehicle solves at
    # t = 2.05 with dt 0.05: half-way points, the plan's velocity, the safe distance 0.7 m
    plan = read_plan("rover_b", plan_json(2.0, [0.1 * k for k in range(21)]), SE2, 2)
    pos, vel, safe = window(plan, 2.05, 0.05, 5, SPEC)
    assert pos[:, 0] == pytest.approx([0.05, 0.1, 0.15, 0.2, 0.25])
    assert vel == pytest.approx(np.tile([1.0, 0.0], (5, 1)))
    assert safe == pytest.approx(np.full(5, 0.7))


def test_beyond_its_end_a_plan_is_held_and_its_radius_grows() -> None:
    plan = read_plan("rover_b", plan_json(0.0, [0.0, 0.1, 0.2]), SE2, 2)  # ends at t = 0.2
    pos, vel, safe = window(plan, 0.1, 0.1, 4, SPEC)  # t = 0.1 .. 0.4
    assert pos[:, 0] == pytest.approx([0.1, 0.2, 0.2, 0.2])
    assert vel[:, 0] == pytest.approx([1.0, 0.0, 0.0, 0.0])
    assert safe == pytest.approx([0.7, 0.7, 0.7 + 1.5 * 0.1, 0.7 + 1.5 * 0.2])


def test_a_stale_plan_grows_from_when_it_stopped_being_believed() -> None:
    plan = read_plan("rover_b", plan_json(0.0, [0.0] * 21), SE2, 2)  # 2 s long, standing
    fresh = window(plan, 0.4, 0.1, 3, SPEC)[2]
    assert fresh == pytest.approx(np.full(3, 0.7))  # 0.4 s old: believed
    stale = window(plan, 0.8, 0.1, 3, SPEC)[2]  # 0.8 s old: believed until 0.5
    assert stale == pytest.approx(0.7 + 1.5 * np.array([0.3, 0.4, 0.5]))


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"{not json", "malformed"),
        (b"[1, 2]", "malformed"),
        (json.dumps({"t": "soon", "status": "ok", "states": []}), "malformed"),
        (json.dumps({"t": 0, "status": "ok", "states": [{"pose": [0, 0]}] * 3}), "malformed"),
        (json.dumps({"t": 0, "status": "ok", "states": [{"p": [0, 0, 0]}] * 3}), "malformed"),
        ('{"t": 0, "status": "ok", "states": [{"pose": [NaN, 0, 0]}, {"pose": [0, 0, 0]}]}',
         "non_finite"),
        ('{"t": Infinity, "status": "ok", "states": []}', "non_finite"),
        (plan_json(0.0, [0.0, 1.0], status="diverged"), "unusable"),
    ],
)  # fmt: skip
def test_bad_plans_are_refused_with_their_reason(payload, reason: str) -> None:
    with pytest.raises(BadPlanError) as e:
        read_plan("rover_b", payload, SE2, 2)
    assert e.value.reason == reason


def test_implausible_plans() -> None:
    too_fast = read_plan("rover_b", plan_json(0.0, [0.0, 0.1, 0.3]), SE2, 2)  # 2 m/s
    with pytest.raises(BadPlanError, match="2.00 m/s between states 1 and 2") as e:
        check_plausible(too_fast, 0.0, SPEC)
    assert e.value.reason == "implausible"
    ahead = read_plan("rover_b", plan_json(5.0, [0.0, 0.1]), SE2, 2)
    with pytest.raises(BadPlanError, match="ahead"):
        check_plausible(ahead, 4.0, SPEC)
    check_plausible(ahead, 5.0, SPEC)  # at the same clock: believed


def test_neighbourhood_counts_refusals_and_fills_nearest_slots_first() -> None:
    hood = Neighbourhood(SPEC, "rover_a", 2)
    assert hood.matches("rover_b") and hood.matches("boat")
    assert not hood.matches("rover_a") and not hood.matches("car")  # itself; not a pattern
    assert not hood.offer("rover_b", plan_json(0.0, [5.0, 5.0]))  # shape unknown: held
    assert hood.needs_shape() == ["rover_b"]
    for name in ("rover_b", "rover_c", "rover_d"):
        hood.set_shape(name, SE2)  # rover_b's held plan is read now
    assert hood.offer("rover_c", plan_json(0.0, [1.0, 1.0]))
    assert hood.offer("rover_d", plan_json(0.0, [3.0, 3.0]))
    assert not hood.offer("rover_d", plan_json(0.0, [0.0, 9.0]))  # 90 m/s
    assert not hood.offer("rover_d", plan_json(0.1, [float("nan"), 0.0]))
    assert not hood.offer("car", plan_json(0.0, [0.0, 0.0]))  # not a neighbour: not counted
    assert hood.rejected == {"implausible": 1, "non_finite": 1}
    assert hood.accepted == 3
    slots = hood.windows(0.0, 0.1, 3, own_position=np.array([0.0, 0.0]))
    assert len(slots) == 2  # the two nearest of three: rover_c at 1 m, rover_d at 3 m
    assert [s[0][0, 0] for s in slots if s is not None] == [1.0, 3.0]
    # an older plan arriving after a newer one does not replace it
    hood.offer("rover_c", plan_json(-1.0, [2.5, 2.5]))
    assert hood.plans()["rover_c"].t == 0.0


def test_the_report_says_whom_it_hears_their_slots_and_the_refusals() -> None:
    now = [100.0]
    hood = Neighbourhood(SPEC, "rover_a", 2, clock=lambda: now[0])
    hood.offer("rover_e", plan_json(0.0, [1.0, 1.0]))  # its ProblemInfo not read yet
    for name in ("rover_b", "rover_c", "rover_d"):
        hood.set_shape(name, SE2)
        hood.alive(name, True)
    hood.offer("rover_b", plan_json(0.0, [4.0, 4.0]))
    hood.offer("rover_c", plan_json(0.2, [1.0, 1.0]))
    hood.offer("rover_d", plan_json(0.2, [2.0, 2.0]))
    hood.offer("rover_d", plan_json(0.3, [0.0, 9.0]))  # 90 m/s
    hood.offer("rover_b", '{"t": 0.4')  # cut short
    hood.alive("rover_d", False)
    report = hood.report("rover_a")
    assert report.listening and report.t is None and report.slots == 2  # nothing solved yet
    assert all(n.slot is None and not n.stale for n in report.neighbours)
    hood.windows(0.6, 0.1, 3, own_position=np.array([0.0, 0.0]))  # a solve at t = 0.6
    report = hood.report("rover_a")
    heard = {n.instance: n for n in report.neighbours}
    assert list(heard) == ["rover_b", "rover_c", "rover_d", "rover_e"]
    assert report.t == 0.6 and report.accepted == 3
    assert report.rejected == {"implausible": 1, "malformed": 1}
    # b is 0.6 s old (beyond stale_after) and 4 m away: no slot; c and d the nearest two
    assert heard["rover_b"].stale and heard["rover_b"].slot is None
    assert heard["rover_b"].t_plan == 0.0 and heard["rover_b"].alive
    assert (heard["rover_c"].slot, heard["rover_d"].slot) == (0, 1)
    assert not heard["rover_c"].stale and not heard["rover_d"].alive
    assert heard["rover_e"].t_plan is None and heard["rover_e"].slot is None
    # what a client parses is what was sent: the report round-trips its JSON Schema's model
    assert type(report).model_validate_json(report.model_dump_json()) == report


def test_the_slots_order_reads_where_each_window_starts() -> None:
    # windows() sorts by _position_at and makes only the nearest slots' windows
    plan = read_plan("rover_b", plan_json(0.3, [0.0, 0.4, 1.1, 1.3], y=0.5), SE2, 2)
    for t in (0.0, 0.3, 0.35, 0.41, 0.5, 0.6, 1.0):
        first = window(plan, t, 0.1, 3, SPEC)[0][0]
        np.testing.assert_allclose(_position_at(plan, t), first, rtol=0, atol=1e-15)


def test_the_record_is_read_whole_while_plans_arrive() -> None:
    # a fleet worker writes its trace while the other workers still publish: the listener's
    # thread appends to `heard` as the trace reads it
    import threading

    hood = Neighbourhood(SPEC, "rover_a", 2)
    hood.set_shape("rover_b", SE2)
    stop = threading.Event()

    def offer() -> None:
        k = 0
        while not stop.is_set():
            hood.offer("rover_b", plan_json(0.01 * k, [0.0, 0.01]))
            k += 1

    thread = threading.Thread(target=offer)
    thread.start()
    try:
        reads = 0
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            rec = hood.record()
            assert len(rec["heard"]) <= rec["accepted"] and rec["rejected"] == {}
            reads += 1
    finally:
        stop.set()
        thread.join()
    assert reads > 10 and hood.accepted > 10


def test_unused_slots_are_none() -> None:
    hood = Neighbourhood(SPEC, "rover_a", 2)
    assert hood.windows(0.0, 0.1, 3) == [None, None]


def test_a_neighbour_without_liveliness_is_dropped_after_the_timeout() -> None:
    now = [100.0]
    hood = Neighbourhood(SPEC, "rover_a", 2, clock=lambda: now[0])
    hood.set_shape("rover_b", SE2)
    hood.alive("rover_b", True)
    hood.offer("rover_b", plan_json(0.0, [1.0, 1.0]))
    hood.alive("rover_b", False)
    now[0] += 0.9
    assert "rover_b" in hood.plans()  # within drop_after (1 s)
    hood.alive("rover_b", True)  # back: it stays
    hood.alive("rover_b", False)
    now[0] += 1.1
    assert hood.plans() == {}
    assert hood.windows(0.0, 0.1, 3) == [None, None]


def test_the_age_of_each_plan_used_is_kept() -> None:
    now = [10.0]
    hood = Neighbourhood(SPEC, "rover_a", 2, clock=lambda: now[0])
    hood.set_shape("rover_b", SE2)
    hood.offer("rover_b", plan_json(1.0, [0.0, 0.0]))
    now[0] = 10.02
    hood.windows(1.3, 0.1, 3)
    now[0] = 10.2
    hood.windows(1.5, 0.1, 3)
    assert list(hood.ages) == pytest.approx([0.3, 0.5])
    # when it was heard, and when a solve first used it (not again at the second solve)
    assert list(hood.heard) == [("rover_b", 1.0, 10.0)]
    assert list(hood.used) == [("rover_b", 1.0, 10.02)]


def test_a_plan_of_another_problem_waits_for_its_problem_info() -> None:
    hood = Neighbourhood(SPEC, "rover_a", 2)
    hood.set_shape("rover_b", Shape("pose", "SE2", 0.1, catalogue_id="old"))
    swapped = json.loads(plan_json(0.0, [1.0, 1.0]))
    swapped["catalogue_id"] = "new"
    assert not hood.offer("rover_b", json.dumps(swapped))
    assert hood.needs_shape() == ["rover_b"] and not hood.rejected  # fetched again, not refused
    hood.set_shape("rover_b", Shape("pose", "SE2", 0.05, catalogue_id="new"))
    assert hood.plans()["rover_b"].times[1] == pytest.approx(0.05)  # read with the new dt


def test_a_plan_ahead_of_this_clock_is_left_out_not_counted() -> None:
    hood = Neighbourhood(SPEC, "rover_a", 2)
    hood.set_shape("rover_b", SE2)
    hood.offer("rover_b", plan_json(5.0, [1.0, 1.0]))
    assert hood.windows(4.0, 0.1, 3) == [None, None]  # 1 s ahead
    assert hood.windows(4.9, 0.1, 3)[0] is not None  # within FUTURE_SLACK_S
    assert not hood.rejected


def test_a_fleet_round_is_delivered_once_every_listener_believes_its_plans() -> None:
    from service.fleet.run import _delivered

    hood = Neighbourhood(SPEC, "rover_a", 2)
    hood.set_shape("rover_b", SE2)
    names = ["rover_a", "rover_b", "car"]  # car: not a neighbour of rover_a
    sent = {("rover_a", 1.0): 0.0, ("rover_b", 1.0): 0.0, ("car", 1.0): 0.0}
    delivered = _delivered([(hood, "rover_a")], names, sent)
    assert not delivered(1.0)  # rover_b's plan of t = 1 not heard yet
    hood.offer("rover_b", plan_json(0.9, [0.0, 0.0]))
    assert not delivered(1.0)  # an older one is not this round's
    hood.offer("rover_b", plan_json(1.0, [0.0, 0.0]))
    assert delivered(1.0)
    assert delivered(1.1)  # nobody put a plan at t = 1.1: nothing to wait for
