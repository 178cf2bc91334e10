"""Closed loop over a problem's reference: a controller against the plant of its model.

Every controller is timed the same way, by wall clock around its solve call, and the plant
(bench.plant: RKMK4 of the problem's own continuous dynamics on the manifold, 4 substeps per
horizon step, optional rate lag, wind and noise) applies its first control for one horizon step.

Tracking error, per tick after the plant step: the position error (metres, in the position's
dimension) against a path reference; for a setpoint, the position component's error if the
setpoint targets it, else |x ⊟ x_ref| stacked over the setpoint's components; for attitude
keyframes the rotation angle |Log(R_ref^T R)| (rad). Clearance: the distance to the nearest
obstacle surface (spheres and circles by centre distance, cylinders in 3-D by their xy).
`trajectory` holds the plant state (wire form) at t = 0 and after every tick.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bench.plant import Plant, position_of
from schemas.messages import USABLE_STATUSES
from schemas.problem import TRANSLATION_REFERENCES, Problem, SetpointReference
from service.manifolds import manifold
from service.obstacles import obstacle_truth
from service.reference import ReferenceTrajectory
from service.solver import Solver

# graphmpc statuses and the baseline's (bench/casadi_baseline.py) that carry a usable control
OK = (*USABLE_STATUSES, "acceptable")  # a constraint_violation plan is flown, as the bridge does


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
    tracking: str = "position"  # what tracking_errors measure: position | setpoint | attitude
    trajectory: list[dict] = field(default_factory=list)  # {t, state} at t = 0 and every tick

    def summary(self, trajectory: bool = True) -> dict:
        ms = np.array([t.ms for t in self.ticks])
        it = np.array([t.iterations for t in self.ticks])
        err = np.array(self.tracking_errors)
        out = {
            "tick_ms": {
                "median": float(np.median(ms)),
                "p95": float(np.percentile(ms, 95)),
                "p99": float(np.percentile(ms, 99)),
                "mean": float(np.mean(ms)),
            },
            "iterations": {"median": float(np.median(it))},
            "tracking": self.tracking,
            "tracking_rmse_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
            "min_clearance_m": float(min(self.clearances)) if self.clearances else None,
            "failed_ticks": self.failures,
        }
        if trajectory:
            out["trajectory"] = self.trajectory
        return out


def clearance(problem: Problem, p: np.ndarray, t: float) -> float | None:
    """Distance from the vehicle's position to the nearest obstacle surface (2-D or 3-D;
    cylinders in 3-D by their horizontal distance)."""
    best = None
    for o in problem.obstacles:
        c, _ = obstacle_truth(o, t)
        d = p - c
        if o.shape == "cylinder" and d.size == 3:
            d = d[:2]
        gap = float(np.linalg.norm(d)) - o.radius
        best = gap if best is None else min(best, gap)
    return best


class TrackingError:
    """The tracking error of a numeric plant state at time t (see the module docstring)."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.reference = ReferenceTrajectory(problem)
        ref = problem.reference
        self.d = problem.position_dim
        self.setpoint: dict[str, np.ndarray] = {}
        self.mans = {c: manifold(m) for c, m in problem.state.items()}
        if ref.type in TRANSLATION_REFERENCES:
            self.kind = "position"
        elif isinstance(ref, SetpointReference):
            self.setpoint = {c: self.mans[c].from_wire(v) for c, v in ref.state.items()}
            pos = problem.position
            self.kind = "position" if pos is not None and pos in self.setpoint else "setpoint"
        else:
            self.kind = "attitude"
            self.rot = next(c for c, m in problem.state.items() if m == "SO3")

    def __call__(self, x: dict[str, np.ndarray], t: float) -> float:
        if self.kind == "position":
            p = position_of(self.problem, x)
            if self.setpoint:
                target = position_of(self.problem, self.setpoint)
            else:
                target = self.reference.kinematics(t).p[: self.d]
            return float(np.linalg.norm(p - target))  # type: ignore[operator]
        if self.kind == "setpoint":
            e = [self.mans[c].local(r, x[c]) for c, r in self.setpoint.items()]
            return float(np.linalg.norm(np.concatenate([np.ravel(v) for v in e])))
        Rref = self.reference.window(t, self.problem.horizon.dt, 1)[0][self.rot]
        return float(np.linalg.norm(self.mans[self.rot].local(Rref, x[self.rot])))


# state, t -> (first control or None, iterations, status); `run` times each call
Controller = Callable[[dict, float], tuple[np.ndarray | None, int, str]]


def graphmpc_controller(problem: Problem, profile: list[dict] | None = None) -> Controller:
    """`profile`, if given, receives each tick's time per phase (Solver.timings, ms)."""
    solver = Solver(problem)

    def control(state: dict, t: float) -> tuple[np.ndarray | None, int, str]:
        sol = solver.solve(state, t)
        if profile is not None:
            profile.append(solver.timings)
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


def run(
    problem: Problem,
    controller: Controller,
    name: str,
    ticks: int,
    progress: Callable[[], None] | None = None,
    plant_options: dict | None = None,
) -> Run:
    """`plant_options` go to bench.plant.Plant (rate_time_constant, wind, noise_std, seed,
    substeps)."""
    dt = problem.horizon.dt
    plant = Plant(problem, **(plant_options or {}))
    error = TrackingError(problem)
    reference = error.reference
    result = Run(name, tracking=error.kind)
    result.trajectory.append({"t": 0.0, "state": plant.state()})
    u_last = None
    for i in range(ticks):
        t = i * dt
        state = plant.state()
        start = time.perf_counter()
        u, iterations, status = controller(state, t)
        tick = Tick((time.perf_counter() - start) * 1000.0, iterations, status)
        result.ticks.append(tick)
        if u is None or tick.status not in OK:
            result.failures += 1
            u = u_last if u_last is not None else _feed_forward(problem, reference, t)
        plant.step(u, dt)
        u_last = u
        t1 = t + dt
        result.trajectory.append({"t": t1, "state": plant.state()})
        result.tracking_errors.append(error(plant.x, t1))
        p = plant.position()
        if p is not None:
            gap = clearance(problem, p, t1)
            if gap is not None:
                result.clearances.append(gap)
        if progress:
            progress()
    return result


def _feed_forward(problem: Problem, reference: ReferenceTrajectory, t: float) -> np.ndarray:
    """The reference's feed-forward control at t (hover thrust, a model's control reference):
    what the plant gets when a controller fails before it ever gave a control."""
    dt = problem.horizon.dt
    return np.asarray(reference.controls(reference.window(t, dt, 2), dt)[0], dtype=float)
