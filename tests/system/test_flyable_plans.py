"""Issue 20's acceptance in closed loop, through the bench's plant (the model's own continuous
dynamics, RK4 substeps): with the model held exactly, `hard: true` barriers keep every shipped
obstacle problem's clearance at the plant within 0.05 m of its margin, and a user's boat (tests/
data/boat.yaml: a current, two buoys on its line) keeps it hard and does not touch a buoy soft.
In-process closed loops, no timing asserted (the figures and their commands: docs/constraints.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.closed_loop import graphmpc_controller, hardened, run
from schemas.load import load_problem
from schemas.problem import Problem
from service.lint import safety_radii
from service.obstacles import obstacle_truth

ROOT = Path(__file__).resolve().parents[2]
BOAT = ROOT / "tests" / "data" / "boat.yaml"

CASES = [  # problem file, ticks (each flies past its obstacles)
    ("problems/static_obstacle.yaml", 110),
    ("problems/moving_obstacle.yaml", 120),
    ("problems/multi_obstacle.yaml", 220),
    ("problems/circle.yaml", 120),
    ("problems/rover.yaml", 120),
    ("problems/quadrotor_expression.yaml", 120),
    ("problems/boat.yaml", 150),
    (str(BOAT), 160),
]


def _worst_margin_gap(problem: Problem, trajectory: list[dict]) -> float:
    """The least (distance to an obstacle's centre line - its safety radius) over the flight:
    ≥ 0 where every margin held at the plant."""
    radii = safety_radii(problem)
    dim = problem.position_dim
    comp = problem.position
    worst = np.inf
    for entry in trajectory:
        wire = entry["state"][comp]
        p = np.asarray(wire[-dim:] if problem.state[comp] == "SE3" else wire[:dim], float)
        for o in problem.obstacles:
            c, _ = obstacle_truth(o, entry["t"])
            d = p[:2] - c[:2] if o.shape == "cylinder" else p - c[:dim]
            worst = min(worst, float(np.linalg.norm(d)) - radii[o.name])
    return worst


@pytest.mark.parametrize("path, ticks", CASES, ids=lambda v: Path(str(v)).stem)
def test_hard_barriers_keep_the_margin_at_the_vehicle(path: str, ticks: int) -> None:
    problem = hardened(load_problem(ROOT / path))
    result = run(problem, graphmpc_controller(problem), "hard", ticks)
    gap = _worst_margin_gap(problem, result.trajectory)
    assert gap >= -0.05, f"{Path(path).stem}: {gap:.3f} m inside the margin"
    assert result.failures == 0


def test_the_soft_boat_trades_clearance_for_tracking_never_physics() -> None:
    problem = load_problem(BOAT)
    result = run(problem, graphmpc_controller(problem), "soft", 160)
    assert min(result.clearances) > 0.0  # never touches a buoy
    assert result.failures == 0
