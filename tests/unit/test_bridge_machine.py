"""The bridge's failsafe and late-solve state machine, driven tick by tick without MAVSDK.

Every transition of service.bridge.machine: fresh plans, late and failed solves (playback of the
previous plan's control for now, then the level attitude), K in a row, stale telemetry, the
measured position diverging from the plan, a stalled loop, no setpoint sent, stop requests,
recovery, and the control bounds projection at the edge.
"""

from __future__ import annotations

import math

import pytest

from schemas.messages import USABLE_STATUSES, Solution
from service.bridge.machine import (
    Failed,
    Failsafe,
    Late,
    Machine,
    Observation,
    Policy,
    Solved,
)
from service.bridge.setpoint import (
    AttitudeSetpoint,
    Edge,
    RateSetpoint,
    edge_from_problem,
    project_control,
)

DT = 0.05  # the plan's step
PERIOD = 0.05  # one control tick: a solve's deadline
V = 1.5  # m/s along x, the plans' motion
BOUNDS = {"omega": ([-3.0, -3.0, -3.0], [3.0, 3.0, 3.0]), "thrust": ([0.0], [25.0])}
EDGE = Edge(mass=1.0, gravity=9.81, hover=0.5, bounds=BOUNDS)
YAW = 30.0  # deg, NED heading the vehicle reports


def plan(t0_p: float = 0.0, status: str = "ok", omega0: float = 0.0, thrust: float = 9.81):
    """A 20-step plan moving along +x at V from x = t0_p, control k's roll rate = omega0 + k/10."""
    controls = [{"omega": [omega0 + k / 10, 0.0, 0.0], "thrust": [thrust]} for k in range(20)]
    states = [
        {"R": [1.0, 0.0, 0.0, 0.0], "p": [t0_p + V * k * DT, 0.0, 1.0], "v": [V, 0.0, 0.0]}
        for k in range(21)
    ]
    return Solution(
        status=status,
        t=0.0,
        controls=controls,
        states=states,
        reference=[],
        cost=0.0,
        iterations=2,
        solve_ms=5.0,
        residuals={},
    )


def machine(**kw) -> Machine:
    return Machine(Policy(period_s=PERIOD, dt=DT, **kw), EDGE)


def obs(now: float, *, age: float = 0.01, x: float | None = None, offboard: bool = True):
    """What the vehicle reports at `now`: by default exactly where the plans predict."""
    p = [V * now if x is None else x, 0.0, 1.0]
    return Observation(now=now, telemetry_age=age, p=p, yaw_deg=YAW, offboard=offboard)


def ok(now: float, **kw) -> Solved:
    return Solved(plan(t0_p=V * now, **kw), measured_at=now, solve_s=0.005)


# Each scenario: one tick per entry, (outcome, expected). The outcome is built for tick time
# t = i * PERIOD; expected is the setpoint source ("plan", "playback", "attitude_hold") or
# "failsafe:<words in the reason>", or None (latched: nothing sent).
OK, LATE, FAIL, SLOW, BADSTATUS, NAN, STALE, FAR = (
    "ok", "late", "fail", "slow", "diverged", "nan", "stale", "far",
)  # fmt: skip
SCENARIOS = {
    "fresh plans fly their first control": [(OK, "plan"), (OK, "plan"), (OK, "plan")],
    "one late solve plays the previous plan back": [(OK, "plan"), (LATE, "playback")],
    "two late solves still play back (K=3)": [(OK, "plan"), (LATE, "playback"), (LATE, "playback")],
    "K late solves in a row: failsafe": [
        (OK, "plan"),
        (LATE, "playback"),
        (LATE, "playback"),
        (LATE, "failsafe:deadline; 3 in a row"),
    ],
    "K failed solves in a row: failsafe": [
        (OK, "plan"),
        (FAIL, "playback"),
        (FAIL, "playback"),
        (FAIL, "failsafe:raised; 3 in a row"),
    ],
    "a slow solve that returns after its deadline counts as late": [
        (OK, "plan"),
        (SLOW, "playback"),
        (SLOW, "playback"),
        (SLOW, "failsafe:deadline"),
    ],
    "an unusable status is a failed solve": [
        (OK, "plan"),
        (BADSTATUS, "playback"),
        (BADSTATUS, "playback"),
        (BADSTATUS, "failsafe:status diverged"),
    ],
    "a non-finite control is a failed solve": [
        (OK, "plan"),
        (NAN, "playback"),
        (NAN, "playback"),
        (NAN, "failsafe:unusable control"),
    ],
    "mixed failures count together": [
        (OK, "plan"),
        (LATE, "playback"),
        (FAIL, "playback"),
        (NAN, "failsafe:3 in a row"),
    ],
    "recovery: an ok solve resets the count": [
        (OK, "plan"),
        (LATE, "playback"),
        (LATE, "playback"),
        (OK, "plan"),
        (LATE, "playback"),
        (LATE, "playback"),
        (OK, "plan"),
    ],
    "late with no plan yet: level attitude": [(LATE, "attitude_hold"), (OK, "plan")],
    "stale telemetry: failsafe at once": [(OK, "plan"), (STALE, "failsafe:telemetry stale")],
    "stale telemetry beats a good solve": [(STALE, "failsafe:telemetry stale")],
    "diverged from the plan's prediction: failsafe within one tick": [
        (OK, "plan"),
        (FAR, "failsafe:diverged from the plan"),
    ],
    "latched: nothing more is sent, ok solves do not resume": [
        (OK, "plan"),
        (STALE, "failsafe:telemetry"),
        (OK, None),
        (OK, None),
        (LATE, None),
    ],
}


def _outcome(kind: str, now: float):
    if kind == LATE:
        return Late("solve missed its 50 ms deadline")
    if kind == FAIL:
        return Failed("solve raised RuntimeError: boom")
    if kind == SLOW:
        return Solved(plan(t0_p=V * now), measured_at=now, solve_s=PERIOD * 1.5)
    if kind == BADSTATUS:
        return Solved(plan(t0_p=V * now, status="diverged"), measured_at=now, solve_s=0.005)
    if kind == NAN:
        return Solved(plan(t0_p=V * now, thrust=math.nan), measured_at=now, solve_s=0.005)
    return ok(now)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_transitions(name):
    m = machine(max_failures=3, plan_max_age_s=0.25, divergence_m=0.5, failsafe="hold")
    for i, (kind, expected) in enumerate(SCENARIOS[name]):
        now = i * PERIOD
        o = obs(now, age=1.0 if kind == STALE else 0.01, x=V * now + 2.0 if kind == FAR else None)
        cmd = m.tick(o, _outcome(kind, now)).command
        where = f"{name}: tick {i} ({kind})"
        if expected is None:
            assert cmd is None, where
        elif expected.startswith("failsafe:"):
            assert isinstance(cmd, Failsafe), f"{where}: {cmd}"
            assert cmd.policy == "hold"
            for word in expected.removeprefix("failsafe:").split(";"):
                assert word.strip() in cmd.reason, f"{where}: {cmd.reason!r}"
            assert m.latched == "hold"
        else:
            assert isinstance(cmd, RateSetpoint | AttitudeSetpoint), f"{where}: {cmd}"
            assert cmd.source == expected, f"{where}: {cmd}"


def test_playback_sends_the_control_for_the_current_time():
    m = machine()
    assert m.tick(obs(0.0), ok(0.0)).command.rates_deg[0] == pytest.approx(0.0)
    # 2.5 steps after the plan's t0: control 2 applies over [t0 + 2 dt, t0 + 3 dt).
    now = 2.5 * DT
    step = m.tick(obs(now), Late("late"))
    assert step.command.source == "playback"
    assert step.command.rates_deg[0] == pytest.approx(math.degrees(0.2))
    assert "late (1 in a row)" == step.reason
    assert m.stats.playback_ticks == 1 and m.stats.deadline_misses == 1


def test_plan_too_old_sends_level_attitude_at_hover_thrust_current_yaw():
    m = machine(max_failures=10, plan_max_age_s=0.12)
    m.tick(obs(0.0), ok(0.0))
    sources = []
    for i in range(1, 6):
        cmd = m.tick(obs(i * PERIOD), Late("late")).command
        sources.append(cmd.source)
    # 0.05, 0.10 within 0.12 s: playback; from 0.15 on: the plan is too old.
    assert sources == ["playback", "playback", "attitude_hold", "attitude_hold", "attitude_hold"]
    assert (cmd.roll_deg, cmd.pitch_deg, cmd.yaw_deg, cmd.thrust) == (0.0, 0.0, YAW, EDGE.hover)
    assert m.stats.attitude_ticks == 3
    # ... and a fresh plan flies again (recovery is not a failsafe).
    assert m.tick(obs(0.3), ok(0.3)).command.source == "plan" and m.latched is None


def test_plan_past_its_horizon_is_not_played_back():
    m = machine(max_failures=100, plan_max_age_s=10.0)
    m.tick(obs(0.0), ok(0.0))
    assert m.tick(obs(19.5 * DT), Late("late")).command.source == "playback"
    assert m.tick(obs(20.5 * DT, x=V * 19.5 * DT), Late("late")).command.source == "attitude_hold"


def test_playback_of_a_non_finite_control_sends_level_instead():
    m = machine()
    m.tick(obs(0.0), ok(0.0))
    m.plan.controls[1] = {"omega": [math.nan, 0.0, 0.0], "thrust": [9.81]}
    assert m.tick(obs(1.2 * DT), Late("late")).command.source == "attitude_hold"


def test_divergence_uses_the_plan_interpolated_for_now_and_only_in_offboard():
    m = machine(divergence_m=0.5)
    m.tick(obs(0.0), ok(0.0))
    # Halfway between steps 1 and 2 the plan predicts x = V * 1.5 dt; 0.4 m off is within 0.5.
    now = 1.5 * DT
    assert m.tick(obs(now, x=V * now + 0.4), ok(now)).command.source == "plan"
    assert m.stats.max_divergence_m == pytest.approx(0.4)
    # Not in offboard (the pilot has not switched): the vehicle is not flying our plan.
    m2 = machine(divergence_m=0.5)
    m2.tick(obs(0.0, offboard=False), ok(0.0))
    assert m2.tick(obs(PERIOD, x=5.0, offboard=False), ok(PERIOD)).command.source == "plan"
    # A plan adopted before offboard started is not held against the first offboard tick.
    assert m2.tick(obs(2 * PERIOD, x=9.0), ok(2 * PERIOD)).command.source == "plan"
    cmd = m2.tick(obs(3 * PERIOD, x=9.0), ok(3 * PERIOD)).command
    assert isinstance(cmd, Failsafe) and "diverged" in cmd.reason


def test_divergence_is_checked_on_late_ticks_too():
    m = machine(divergence_m=0.5)
    m.tick(obs(0.0), ok(0.0))
    cmd = m.tick(obs(PERIOD, x=3.0), Late("late")).command
    assert isinstance(cmd, Failsafe) and "diverged" in cmd.reason


def test_constraint_violation_plans_are_flown_and_counted():
    m = machine()
    for i in range(4):
        sol = Solved(plan(V * i * PERIOD, "constraint_violation"), i * PERIOD, 0.005)
        assert m.tick(obs(i * PERIOD), sol).command.source == "plan"
    assert m.stats.constraint_violations == 4 and m.stats.failures == 0


def test_the_largest_dynamics_defect_flown_is_kept():
    m = machine()
    for i, defect in enumerate((1e-8, 3e-4, 2e-6)):
        sol = plan(V * i * PERIOD, "constraint_violation" if defect > 1e-4 else "ok")
        sol.dynamics_defect = defect
        m.tick(obs(i * PERIOD), Solved(sol, i * PERIOD, 0.005))
    assert m.stats.max_dynamics_defect == 3e-4


def test_controls_outside_the_bounds_are_projected_and_counted():
    m = machine()
    sol = plan(omega0=5.0, thrust=40.0)  # roll rate 5 rad/s > 3; thrust 40 N > 25
    cmd = m.tick(obs(0.0), Solved(sol, 0.0, 0.005)).command
    assert cmd.projected and cmd.rates_deg[0] == pytest.approx(math.degrees(3.0))
    assert cmd.thrust == pytest.approx(min(1.0, 25.0 / 9.81 * 0.5))
    assert m.stats.projected == 1
    # The playback path projects too.
    cmd = m.tick(obs(PERIOD), Late("late")).command
    assert cmd.source == "playback" and cmd.projected and m.stats.projected == 2
    # Within the bounds: nothing is counted.
    m.tick(obs(2 * PERIOD), ok(2 * PERIOD))
    assert m.stats.projected == 2


@pytest.mark.parametrize(
    ("u", "want", "moved"),
    [
        ({"omega": [1.0, -2.0, 0.0]}, {"omega": [1.0, -2.0, 0.0]}, False),
        ({"omega": [3.5, -4.0, 0.0]}, {"omega": [3.0, -3.0, 0.0]}, True),
        ({"thrust": [-1.0]}, {"thrust": [0.0]}, True),
        ({"thrust": [25.0 + 1e-12]}, {"thrust": [25.0]}, False),  # round-off is not counted
        ({"acc": [0.0, 0.0, 99.0]}, {"acc": [0.0, 0.0, 99.0]}, False),  # no bound: as it is
    ],
)
def test_project_control(u, want, moved):
    got, did = project_control(u, BOUNDS)
    assert {k: pytest.approx(v) for k, v in want.items()} == got and did is moved


def test_project_control_leaves_nan_for_the_caller_to_reject():
    got, _ = project_control({"thrust": [math.nan]}, BOUNDS)
    assert math.isnan(got["thrust"][0])
    with pytest.raises(ValueError):
        EDGE.rates({"omega": [0.0, 0.0, 0.0], "thrust": [math.nan]})


# stop(policy) after a latched failsafe: (configured, latched, requested) -> commanded or None
STOPS = [
    ("hover", None, None, "hold"),  # hover escalates: nothing would stream it after the stop
    ("hold", None, None, "hold"),
    ("land", None, None, "land"),
    ("hold", None, "land", "land"),
    ("hold", "hold", None, None),  # already holding
    ("hover", "hover", None, "hold"),  # a hover failsafe still needs the hold at the stop
    ("hold", "land", None, None),  # a landing is never downgraded
    ("hold", "land", "hold", None),
    ("hold", "hold", "land", "land"),
]


@pytest.mark.parametrize(("configured", "latched", "requested", "expected"), STOPS)
def test_stop(configured, latched, requested, expected):
    m = machine(failsafe=configured)
    m.latched = latched
    cmd = m.stop(requested)
    if expected is None:
        assert cmd is None
    else:
        assert cmd == Failsafe(expected, "bridge stopping") and m.latched == expected


def test_stop_rejects_an_unknown_policy():
    with pytest.raises(ValueError, match="failsafe must be one of"):
        machine().stop("crash")


# watch(now, telemetry_age, since_sent) between ticks, K=3 at 20 Hz: the send limit is
# max(3 * 0.05, 0.3) + 0.05 = 0.35 s.
WATCH = [
    (0.01, 0.05, None),
    (0.29, 0.34, None),
    (0.31, 0.05, "telemetry stale"),
    (0.01, 0.36, "no setpoint sent"),
]


@pytest.mark.parametrize(("age", "since_sent", "reason"), WATCH)
def test_watch(age, since_sent, reason):
    m = machine(failsafe="land")
    cmd = m.watch(1.0, age, since_sent)
    if reason is None:
        assert cmd is None and m.latched is None
    else:
        assert cmd.policy == "land" and reason in cmd.reason and m.latched == "land"
        assert m.watch(1.1, age, since_sent) is None  # latched once


def test_stalled_loop_latches_once_and_blocks_later_plans():
    m = machine(failsafe="hover")
    m.tick(obs(0.0), ok(0.0))
    cmd = m.stalled("bridge loop stalled (last body rate 0.40 s old)")
    assert cmd == Failsafe("hover", "bridge loop stalled (last body rate 0.40 s old)")
    assert m.stalled("again") is None
    assert m.tick(obs(PERIOD), ok(PERIOD)).command is None
    assert m.stats.failsafes == 1


@pytest.mark.parametrize(
    ("field", "kw"),
    [
        ("period_s", {"period_s": 0.0}),
        ("dt", {"dt": -1.0}),
        ("max_failures", {"max_failures": 0}),
        ("telemetry_timeout_s", {"telemetry_timeout_s": 0.0}),
        ("plan_max_age_s", {"plan_max_age_s": -0.1}),
        ("divergence_m", {"divergence_m": 0.0}),
        ("failsafe", {"failsafe": "panic"}),
    ],
)
def test_policy_names_the_bad_field(field, kw):
    args = {"period_s": PERIOD, "dt": DT, **kw}
    with pytest.raises(ValueError, match=field):
        Policy(**args)


def test_retune_applies_new_bounds():
    m = machine()
    m.retune(edge=Edge(1.0, 9.81, 0.5, {"omega": ([-1.0] * 3, [1.0] * 3)}))
    cmd = m.tick(obs(0.0), ok(0.0)).command  # control 0's roll rate is 0: within
    assert not cmd.projected
    cmd = m.tick(obs(2.5 * DT), Solved(plan(omega0=2.0), 2.5 * DT, 0.005)).command
    assert cmd.projected and cmd.rates_deg[0] == pytest.approx(math.degrees(1.0))


def test_edge_from_problem_reads_bounds_and_hover():
    from schemas.load import load_problem

    edge = edge_from_problem(load_problem("problems/circle.yaml"))
    assert edge.hover == 0.5 and edge.mass == 1.0
    assert edge.bounds["omega"] == ([-3.0, -3.0, -3.0], [3.0, 3.0, 3.0])
    assert edge_from_problem(load_problem("problems/circle.yaml"), hover_thrust=0.4).hover == 0.4


# --------------------------------------------- the plan clock and the prepared solve (RTI)
def test_plan_clock_ticks_on_a_fixed_grid():
    from service.bridge.clock import PlanClock

    clock = PlanClock(20.0)
    assert clock.tick(7.0) == (0.0, 7.0) and clock.next_tick(7.0) is None  # not started
    assert clock.next_t(0.0, DT) is None  # no grid before offboard: nothing to prepare
    clock.start(100.0)
    # A tick woken a little early or late is the grid's tick k, indexed from t0 + k / rate.
    for now in (100.1497, 100.15, 100.1521):
        t, at = clock.tick(now)
        assert t == 3 / 20 and at == pytest.approx(100.15)
        assert clock.next_tick(now) == pytest.approx(100.2)
    # A tick more than half a period late takes the next grid point; no burst after it.
    assert clock.tick(100.18)[0] == 4 / 20 and clock.next_tick(100.18) == pytest.approx(100.25)
    assert clock.elapsed(100.18) == pytest.approx(0.18)
    # The next tick's time, when the shift is a whole number of steps.
    assert clock.next_t(3 / 20, 0.05) == 4 / 20  # one step
    assert clock.next_t(3 / 20, 0.025) == 4 / 20  # two steps
    assert clock.next_t(3 / 20, 0.03) is None  # 1.67 steps: not prepared
    assert clock.next_t(3 / 20, 0.1) is None  # half a step
    assert PlanClock(50.0, 0.0).next_t(0.0, 0.05) is None  # 0.4 steps


def test_clocks_sharing_an_origin_start_on_the_first_ones_time_zero():
    """A fleet's bridges (service/fleet/mavlink.py): whichever enters offboard first sets plan
    time 0 for all, so their plans' times compare; a lone clock starts on its own offboard."""
    from service.bridge.clock import ClockOrigin, PlanClock

    origin = ClockOrigin()
    a, b = PlanClock(10.0, origin=origin), PlanClock(10.0, origin=origin)
    assert b.t0 is None and b.tick(50.0) == (0.0, 50.0)  # b not in offboard yet
    a.start(50.0)
    b.start(51.23)  # b enters offboard 1.23 s later: on a's grid, 1.2 s into the plan
    assert a.t0 == b.t0 == origin.t0 == 50.0
    assert b.tick(51.23) == (pytest.approx(1.2), pytest.approx(51.2))
    assert a.tick(51.23) == b.tick(51.23)
    alone = PlanClock(10.0)
    alone.start(51.23)
    assert alone.tick(51.23)[0] == 0.0


def test_processes_share_an_origin_through_a_file(tmp_path):
    """A fleet of `graphmpc run` processes (--clock-file): the first claim writes its time, a
    later one (another process, another object) reads it; a damaged file is an error."""
    from service.bridge.clock import FileClockOrigin, PlanClock

    path = tmp_path / "clock"
    first, second = FileClockOrigin(path), FileClockOrigin(path)
    assert first.claim(1234.5) == 1234.5
    late = PlanClock(10.0, origin=second)
    late.start(1236.0)
    assert late.t0 == 1234.5 and late.tick(1236.0)[0] == pytest.approx(1.5)
    bad = tmp_path / "bad"
    bad.write_text("nan\n")
    with pytest.raises(ValueError, match="not a time"):
        FileClockOrigin(bad).claim(1.0)


def _circle_worker():
    from pathlib import Path

    from schemas.load import load_problem
    from service.bridge.worker import SolveWorker
    from service.server.instance import Instance

    text = Path("problems/circle.yaml").read_text()
    inst = Instance("circle", load_problem("problems/circle.yaml"), text)
    return inst, SolveWorker(inst.claim("bridge"), inst.prepare)


def _run_ticks(worker, ticks, state):
    """(t, prepare_t) per tick, each flying to its plan's x_1; the outcomes."""
    import asyncio
    import time

    from schemas.messages import SolveRequest

    async def go():
        out = []
        for t, nxt in ticks:
            before = worker.prepares
            o = await worker.within(SolveRequest(state=state, t=t), 30.0, t)
            assert isinstance(o, Solved), o
            out.append(o)
            worker.prepare(nxt)  # as the loop does once the tick's setpoint is out
            end = time.monotonic() + 30.0  # the preparation runs after the reply
            while nxt is not None and worker.prepares == before and time.monotonic() < end:
                await asyncio.sleep(0.005)
            state.update(o.solution.states[1])
        return out

    try:
        return asyncio.run(go())
    finally:
        worker.close()


def test_the_bridge_worker_prepares_the_next_grid_solve_and_falls_back_off_grid():
    import numpy as np

    def plan_of(o):
        return np.array([np.concatenate([u[c] for c in sorted(u)]) for u in o.solution.controls])

    inst, worker = _circle_worker()
    state = dict(inst.problem.initial_state)
    ticks = [(0.0, 0.05), (0.05, 0.10), (0.163, 0.213), (0.213, None)]
    out = _run_ticks(worker, ticks, state)
    # The second solve was at the prepared time; the third (a tick off the grid) was not and
    # fell back to a plain solve; the fourth was again at its prepared time.
    assert [o.prepared for o in out] == [False, True, False, True]
    assert worker.prepares == 3 and worker.prepare_ms > 0.0
    assert all(o.solution.status in USABLE_STATUSES for o in out), out
    # The same ticks without preparation: the same plans (to the prepared step's rounding).
    ref, plain = _circle_worker()
    plain._prepare = None
    state = dict(ref.problem.initial_state)
    base = _run_ticks(plain, [(t, None) for t, _ in ticks], state)
    assert not any(o.prepared for o in base)
    for a, b in zip(out, base, strict=True):
        np.testing.assert_allclose(plan_of(a), plan_of(b), atol=1e-5)


def test_pending_obstacle_updates_are_not_prepared_over():
    from schemas.messages import ObstacleUpdate, SolveRequest

    inst, worker = _circle_worker()
    worker.close()
    inst.solve(SolveRequest(state=dict(inst.problem.initial_state), t=0.0))
    assert inst.prepare(0.05)
    inst.queue_obstacles([ObstacleUpdate(name="ball", position=[0.0, 2.1, 1.0])])
    assert not inst.prepare(0.10)  # the solve applies the update, as it always has
    assert inst.solve(SolveRequest(state=dict(inst.problem.initial_state), t=0.10)).status
    assert not inst.prepare(float("nan")) and not inst.prepare(0.10 + 100.0)
