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

Constraint figures (graphmpc's controllers): per tick the largest barrier violation (cbf, vcbf,
geofence, barrier, inequality, in the CBF condition's units) at each barrier family's first step,
the one the flown control shapes, read off the Solution (a hard factor's ConstraintReport, a
soft one's residual times its sigma), and the largest control-bound violation over the whole
plan. `hardened` makes a problem's barriers and bounds `hard: true` (docs/constraints.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bench.casadi_baseline import CasadiMpc
from bench.plant import Plant, position_of
from schemas.messages import USABLE_STATUSES, Solution
from schemas.problem import TRANSLATION_REFERENCES, Problem, SetpointReference
from service.manifolds import manifold
from service.obstacles import obstacle_truth
from service.reference import ReferenceTrajectory
from service.solver import Solver

# graphmpc statuses and the baseline's (bench/casadi_baseline.py) that carry a usable control
OK = (*USABLE_STATUSES, "acceptable")  # a constraint_violation plan is flown, as the bridge does
BARRIER_KINDS = ("cbf", "vcbf", "geofence", "barrier", "inequality")


def hardened(problem: Problem, barrier_sigma: float | None = None) -> Problem:
    """The problem with every barrier (BARRIER_KINDS) and the control bounds `hard: true`;
    `barrier_sigma`, if given, replaces every barrier's sigma (hard: its initial penalty)."""
    return with_barrier_sigma(problem, barrier_sigma, hard=True)


def with_barrier_sigma(problem: Problem, sigma: float | None, hard: bool = False) -> Problem:
    """The problem with every barrier's sigma replaced (None: kept), `hard` on barriers and
    bounds if asked."""
    data = problem.model_dump(mode="json", exclude_unset=True)
    for f in data["factors"]:
        if f["type"] in BARRIER_KINDS and sigma is not None:
            f["sigma"] = sigma
        if hard and f["type"] in (*BARRIER_KINDS, "control_bounds"):
            f["hard"] = True
    return Problem.model_validate(data)


@dataclass
class Tick:
    ms: float
    iterations: int
    status: str
    barrier_violation: float | None = None  # largest at a barrier family's first step
    bound_violation: float | None = None  # largest control-bound violation of the plan
    prepare_ms: float | None = None  # the next tick's preparation, after this one (untimed)
    dynamics_defect: float | None = None  # the plan's largest dynamics defect (graphmpc's)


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
        barrier = [t.barrier_violation for t in self.ticks if t.barrier_violation is not None]
        bound = [t.bound_violation for t in self.ticks if t.bound_violation is not None]
        prep = np.array([t.prepare_ms for t in self.ticks if t.prepare_ms is not None])
        defect = [t.dynamics_defect for t in self.ticks if t.dynamics_defect is not None]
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
            "max_first_step_barrier_violation": max(barrier) if barrier else None,
            "max_control_bound_violation": max(bound) if bound else None,
            "constraint_violation_ticks": sum(
                t.status == "constraint_violation" for t in self.ticks
            ),
            "max_dynamics_defect": max(defect) if defect else None,
        }
        if prep.size:  # real-time iteration: tick_ms is the feedback phase alone
            out["prepare_ms"] = {
                "median": float(np.median(prep)),
                "p99": float(np.percentile(prep, 99)),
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
            self.setpoint = {c: self.mans[c].codec.decode(v) for c, v in ref.state.items()}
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


# state, t -> (first control or None, iterations, status[, constraint figures]); `run` times
# each call; the optional fourth element, called after the timing, gives {"barrier": float,
# "bounds": float} (see the top)
Controller = Callable[[dict, float], tuple]


class ConstraintFigures:
    """A Solution's barrier violation at each barrier family's first step and its plan's
    control-bound violation (module docstring), for one compiled problem."""

    def __init__(self, solver: Solver):
        problem = solver.problem
        self.first: dict[str, float] = {}  # soft: first-step name -> its sigma
        self.first_hard: set[str] = set()
        for fam in solver.program.families:
            if fam.kind not in BARRIER_KINDS:
                continue
            sigma = 1.0 / np.diag(np.asarray(fam.whiten, dtype=float))
            for template, sl in fam.names:
                name = template.format(k=fam.steps.start)
                if fam.hard:
                    self.first_hard.add(name)
                else:
                    self.first[name] = float(np.max(sigma[sl]))
        lo, hi = np.array(problem.control_box(), dtype=float)
        self.bounds = [(name, lo[sl], hi[sl]) for name, sl in problem.control_slices().items()]

    def __call__(self, sol: Solution) -> dict:
        barrier = max((sol.residuals.get(n, 0.0) * s for n, s in self.first.items()), default=0.0)
        for c in sol.constraints:
            if c.name in self.first_hard:
                barrier = max(barrier, c.violation)
        bounds = 0.0
        for u in sol.controls:
            for name, lo, hi in self.bounds:
                x = np.asarray(u[name], float)
                bounds = max(bounds, float(np.max(np.maximum(x - hi, lo - x), initial=0.0)))
        return {"barrier": barrier, "bounds": bounds, "defect": sol.dynamics_defect}


def graphmpc_controller(
    problem: Problem, profile: list[dict] | None = None, prepare: bool = False
) -> Controller:
    """`profile`, if given, receives each tick's time per phase (Solver.timings, ms).
    `prepare`: after each tick, outside its timing, `Solver.prepare` the next one (real-time
    iteration: the timed tick is the feedback phase; the preparation is timed on its own)."""
    solver = Solver(problem)
    figures = ConstraintFigures(solver)
    dt = problem.horizon.dt

    def control(state: dict, t: float) -> tuple:
        # the tick builds what the loop flies, u_0 and the status, as the acados and CasADi
        # baselines' ticks do; the plan and residuals by name are built after the timing
        sol = solver.solve(state, t, detail="first_control")
        if profile is not None:
            profile.append(solver.timings)
        u = np.concatenate([sol.controls[0][c] for c in problem.controls]) if sol.controls else None

        def after() -> dict:  # called after the timing
            out = figures(solver.expand(sol))
            if prepare:
                start = time.perf_counter()
                solver.prepare(t + dt)
                out["prepare_ms"] = (time.perf_counter() - start) * 1000.0
            return out

        return u, sol.iterations, sol.status, after

    return control


def graphmpc_hard_controller(
    problem: Problem, profile: list[dict] | None = None, prepare: bool = False
) -> Controller:
    """graphmpc on `hardened(problem)`: every barrier and the control bounds hard."""
    return graphmpc_controller(hardened(problem), profile, prepare)


def casadi_controller(problem: Problem) -> Controller:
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


def graphmpc_rti_controller(problem: Problem, profile: list[dict] | None = None) -> Controller:
    """graphmpc preparing each next tick (`--prepare`): the timed tick is the feedback phase."""
    return graphmpc_controller(problem, profile, prepare=True)


def acados_controller(problem: Problem, mode: str = "realtime") -> Controller:
    """acados SQP-RTI (mode realtime) or full SQP (converge): bench/acados_baseline.py."""
    from bench.acados_baseline import controller

    return controller(problem, mode)


CONTROLLERS = {
    "graphmpc": graphmpc_controller,
    "graphmpc-rti": graphmpc_rti_controller,
    "graphmpc-hard": graphmpc_hard_controller,
    "casadi": casadi_controller,
    "dfbc": dfbc_controller,
    "acados": acados_controller,
    "acados-sqp": lambda problem: acados_controller(problem, "converge"),
}


class Loop:
    """One closed loop, advanced a tick at a time (so that several can run interleaved)."""

    def __init__(
        self,
        problem: Problem,
        controller: Controller,
        name: str,
        plant_options: dict | None = None,
    ):
        self.problem, self.controller = problem, controller
        self.plant = Plant(problem, **(plant_options or {}))
        self.error = TrackingError(problem)
        self.result = Run(name, tracking=self.error.kind)
        self.result.trajectory.append({"t": 0.0, "state": self.plant.state()})
        self.u_last: np.ndarray | None = None

    def tick(self, i: int) -> None:
        problem, plant, result = self.problem, self.plant, self.result
        dt = problem.horizon.dt
        t = i * dt
        state = plant.state()
        start = time.perf_counter()
        out = self.controller(state, t)
        ms = (time.perf_counter() - start) * 1000.0
        u, iterations, status = out[:3]
        tick = Tick(ms, iterations, status)
        if len(out) > 3:
            figures = out[3]()
            tick.barrier_violation = figures["barrier"]
            tick.bound_violation = figures["bounds"]
            tick.prepare_ms = figures.get("prepare_ms")
            tick.dynamics_defect = figures.get("defect")
        result.ticks.append(tick)
        if u is None or tick.status not in OK:
            result.failures += 1
            u = self.u_last if self.u_last is not None else _feed_forward(
                problem, self.error.reference, t
            )  # fmt: skip
        plant.step(u, dt)
        self.u_last = u
        t1 = t + dt
        result.trajectory.append({"t": t1, "state": plant.state()})
        result.tracking_errors.append(self.error(plant.x, t1))
        p = plant.position()
        if p is not None:
            gap = clearance(problem, p, t1)
            if gap is not None:
                result.clearances.append(gap)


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
    loop = Loop(problem, controller, name, plant_options)
    for i in range(ticks):
        loop.tick(i)
        if progress:
            progress()
    return loop.result


def run_interleaved(loops: list[Loop], ticks: int) -> list[Run]:
    """Several closed loops, tick i of each in turn: their tick times are measured under the
    same machine load, so their ratios mean something on a shared machine."""
    for i in range(ticks):
        for loop in loops:
            loop.tick(i)
    return [loop.result for loop in loops]


def _feed_forward(problem: Problem, reference: ReferenceTrajectory, t: float) -> np.ndarray:
    """The reference's feed-forward control at t (hover thrust, a model's control reference):
    what the plant gets when a controller fails before it ever gave a control."""
    dt = problem.horizon.dt
    return np.asarray(reference.controls(reference.window(t, dt, 2), dt)[0], dtype=float)
