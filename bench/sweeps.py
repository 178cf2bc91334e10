"""Problem variants for `graphmpc bench --sweep`: horizon length, obstacle count and realtime
iterations per tick."""

from __future__ import annotations

import math

from schemas.problem import Obstacle, Problem, VcbfFactor


def with_horizon(problem: Problem, steps: int) -> Problem:
    data = problem.model_dump()
    data["horizon"]["steps"] = steps
    return Problem.model_validate(data)


def with_obstacles(problem: Problem, count: int) -> Problem:
    """`count` small spheres beside the reference path (0.6 m off a circle of the path's radius),
    evenly spread, so every CBF factor is evaluated and some switch on near the path."""
    data = problem.model_dump()
    ref = data["reference"]
    radius = ref.get("radius", 2.0)
    height = ref.get("height", 1.0)
    obstacles = []
    for i in range(count):
        ang = 2.0 * math.pi * (i + 0.5) / max(count, 1)
        r = radius + (0.6 if i % 2 == 0 else -0.6)
        obstacles.append(
            Obstacle(
                name=f"o{i}",
                shape="sphere",
                center=[r * math.cos(ang), r * math.sin(ang), height],
                radius=0.2,
            ).model_dump()
        )
    data["obstacles"] = obstacles
    has_cbf = any(f["type"] in ("cbf", "vcbf") for f in data["factors"])
    if count and not has_cbf:
        data["factors"].append(
            VcbfFactor(type="vcbf", alpha=2.0, gamma=0.3, margin=0.2, sigma=0.02).model_dump()
        )
    if not count:
        data["factors"] = [f for f in data["factors"] if f["type"] not in ("cbf", "vcbf")]
    for f in data["factors"]:
        if f["type"] in ("cbf", "vcbf"):
            f["obstacles"] = None
    return Problem.model_validate(data)


def with_iterations(problem: Problem, iterations: int) -> Problem:
    """Realtime mode with this many iterations a tick (issue 9: the tracking cost of 1 against
    2 iterations of the real-time iteration)."""
    data = problem.model_dump()
    data["solver"].update(mode="realtime", iterations=iterations)
    return Problem.model_validate(data)


SWEEPS = {"horizon": with_horizon, "obstacles": with_obstacles, "iterations": with_iterations}
