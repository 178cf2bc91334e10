"""Closed loop over a problem's reference: a controller against the RK4 plant of its model.

Every controller is timed the same way, by wall clock around its solve call, and the plant
(service.sim.plant: RK4 of eq. (24) with drag) applies its first control for one horizon step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from schemas.problem import Problem
from service.obstacles import obstacle_truth
from service.reference import ReferenceTrajectory
from service.sim.plant import make_plant
from service.solver import Solver

# graphmpc statuses and the baseline's (bench/casadi_baseline.py) that carry a usable control
OK = ("ok", "converged", "max_iterations", "deadline", "acceptable")


@dataclass
class Tick:
    ms: float
    iterations: int
    status: str


@dataclass
class Run:
    name: str
    ticks: list[Tick] = field(default_factory=list)
    tracking_errors: list[float] = field(default_factory=list)
    clearances: list[float] = field(default_factory=list)
    failures: int = 0

    def summary(self) -> dict:
        ms = np.array([t.ms for t in self.ticks])
        it = np.array([t.iterations for t in self.ticks])
        err = np.array(self.tracking_errors)
        return {
            "tick_ms": {
                "median": float(np.median(ms)),
                "p95": float(np.percentile(ms, 95)),
                "p99": float(np.percentile(ms, 99)),
                "mean": float(np.mean(ms)),
            },
            "iterations": {"median": float(np.median(it))},
            "tracking_rmse_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
            "min_clearance_m": float(min(self.clearances)) if self.clearances else None,
            "failed_ticks": self.failures,
        }


def clearance(problem: Problem, p: np.ndarray, t: float) -> float | None:
    """Distance from the vehicle's centre to the nearest obstacle surface (cylinders in xy)."""
    best = None
    for o in problem.obstacles:
        c, _ = obstacle_truth(o, t)
        d = p - c
        if o.shape == "cylinder":
            d = d[:2]
        gap = float(np.linalg.norm(d)) - o.radius
        best = gap if best is None else min(best, gap)
    return best


# state, t -> (first control or None, iterations, status); `run` times each call
Controller = Callable[[dict, float], tuple[np.ndarray | None, int, str]]


def graphmpc_controller(problem: Problem) -> Controller:
    solver = Solver(problem)

    def control(state: dict, t: float) -> tuple[np.ndarray | None, int, str]:
        sol = solver.solve(state, t)
        u = np.concatenate([sol.controls[0][c] for c in problem.controls]) if sol.controls else None
        return u, sol.iterations, sol.status

    return control


def casadi_controller(problem: Problem) -> Controller:
    from bench.casadi_baseline import CasadiMpc

    mpc = CasadiMpc(problem)

    def control(state: dict, t: float) -> tuple[np.ndarray | None, int, str]:
        res = mpc.solve(state, t)
        u = np.asarray(res.controls[0], float) if res.ok else None
        return u, int(res.iterations), str(res.status)

    return control


def dfbc_controller(problem: Problem) -> Controller:
    from bench.dfbc import Dfbc

    law = Dfbc(problem)
    return lambda state, t: (law.control(state, t), 0, "ok")


CONTROLLERS = {
    "graphmpc": graphmpc_controller,
    "casadi": casadi_controller,
    "dfbc": dfbc_controller,
}


def _apply(plant: object, problem: Problem, u: np.ndarray, dt: float) -> None:
    kind = problem.model.type
    if kind == "quadrotor":
        plant.step(u[:3], float(u[3]), dt)  # type: ignore[attr-defined]
    elif kind == "universal":
        plant.step(u[:3], u[3:6], dt)  # type: ignore[attr-defined]
    else:
        plant.step(u, dt)  # type: ignore[attr-defined]


def run(
    problem: Problem,
    controller: Controller,
    name: str,
    ticks: int,
    progress: Callable[[], None] | None = None,
    plant_options: dict | None = None,
) -> Run:
    """`plant_options` go to the plant (e.g. rate_time_constant, wind, noise_std, seed)."""
    dt = problem.horizon.dt
    plant = make_plant(problem, **(plant_options or {}))
    reference = ReferenceTrajectory(problem)
    result = Run(name)
    u_last = None
    for i in range(ticks):
        t = i * dt
        start = time.perf_counter()
        u, iterations, status = controller(plant.state(), t)  # type: ignore[attr-defined]
        tick = Tick((time.perf_counter() - start) * 1000.0, iterations, status)
        result.ticks.append(tick)
        if u is None or tick.status not in OK:
            result.failures += 1
            u = u_last if u_last is not None else _hover(problem)
        _apply(plant, problem, u, dt)
        u_last = u
        t1 = t + dt
        if "p" in problem.state:
            p = np.asarray(plant.p)  # type: ignore[attr-defined]
            result.tracking_errors.append(float(np.linalg.norm(p - reference.kinematics(t1).p)))
            gap = clearance(problem, p, t1)
            if gap is not None:
                result.clearances.append(gap)
        else:
            Rref = reference.window(t1, dt, 1)[0]["R"]
            R = np.asarray(plant.R)  # type: ignore[attr-defined]
            cos = np.clip(0.5 * (np.trace(Rref.T @ R) - 1.0), -1.0, 1.0)
            result.tracking_errors.append(float(np.arccos(cos)))
        if progress:
            progress()
    return result


def _hover(problem: Problem) -> np.ndarray:
    from service.models import make_model

    return make_model(problem.model).hover_control()
