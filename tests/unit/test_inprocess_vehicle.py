"""The in-process vehicle (service.sim.inprocess) ticked by hand: the plant follows the plans,
what it publishes is what the dashboard reads, and a failing solve holds the last control."""

from __future__ import annotations

import numpy as np

from schemas.load import load_problem
from schemas.messages import Plan, SolveRequest, Status
from service.server.instance import reply_from
from service.sim.inprocess import InProcessVehicle
from service.solver import Solver


def test_ticks_follow_the_reference_and_publish_plans_and_status() -> None:
    rover = load_problem("problems/rover.yaml")
    solver = Solver(rover)
    published: list[tuple[str, object]] = []
    vehicle = InProcessVehicle(
        rover,
        lambda req: reply_from(solver.solve(req.state, req.t), "rover"),
        instance="rover",
        publish=lambda suffix, msg: published.append((suffix, msg)),
        plan_of=lambda reply, seq: Plan(**reply.model_dump(), seq=seq),
    )
    for _ in range(30):
        vehicle._tick()
    assert vehicle.ticks == 30 and vehicle.failures == 0
    assert abs(vehicle.sim_time - 30 * vehicle.period) < 1e-9
    assert vehicle.plant.x["pose"][0] > 1.0  # it drove east along the first leg
    assert vehicle.tracking_error_m is not None and vehicle.tracking_error_m < 0.3
    plans = [m for s, m in published if s == "plan"]
    statuses = [m for s, m in published if s == "status"]
    assert len(plans) == 30 and [p.seq for p in plans] == list(range(1, 31))
    assert all(isinstance(s, Status) and s.state == "offboard" for s in statuses)


def test_a_failing_solve_holds_the_last_control_and_is_counted() -> None:
    rover = load_problem("problems/rover.yaml")
    solver = Solver(rover)
    calls = {"n": 0}

    def solve(req: SolveRequest):
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("solver crashed")
        return reply_from(solver.solve(req.state, req.t), "rover")

    vehicle = InProcessVehicle(rover, solve, instance="rover")
    for _ in range(5):
        vehicle._tick()
    held = vehicle.u_last.copy()
    vehicle._tick()
    assert vehicle.failures == 1 and "solve failed" in vehicle.status.reason
    np.testing.assert_array_equal(vehicle.u_last, held)
