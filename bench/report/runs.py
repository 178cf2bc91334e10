"""The report's closed loops: `Job`s declared by the figures, run by bench.closed_loop.run."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from bench.closed_loop import CONTROLLERS, OK, Run, run
from bench.plant import position_of
from schemas.problem import Problem
from service.manifolds import manifold

ROOT = Path(__file__).resolve().parents[2]
# the bench's disturbed plant (`graphmpc bench --rate-lag 0.05 --wind 1.0 0.5 0`)
DISTURBED = {"rate_time_constant": 0.05, "wind": [1.0, 0.5, 0.0]}


@dataclass
class Config:
    quick: bool = False

    def pick(self, full, quick):
        return quick if self.quick else full


@dataclass
class Job:
    key: str
    problem: Problem
    ticks: int
    controller: str = "graphmpc"
    plant: dict | None = None

    def execute(self, progress: Callable[[], None] | None = None) -> Result:
        return execute(self, progress)


@dataclass
class Result:
    """A job's Run plus the control the plant applied each tick (the Run does not keep it)."""

    job: Job
    run: Run
    controls: list[np.ndarray] = field(default_factory=list)

    @property
    def problem(self) -> Problem:
        return self.job.problem

    @property
    def failures(self) -> int:
        return self.run.failures

    @property
    def t(self) -> np.ndarray:
        """Times of the trajectory samples (t = 0, then after each tick)."""
        return np.array([s["t"] for s in self.run.trajectory])

    @property
    def t_ticks(self) -> np.ndarray:
        """Times after each tick: where tracking errors and clearances are measured."""
        return self.t[1:]

    def positions(self) -> np.ndarray:
        p = self.problem
        mans = {c: manifold(m) for c, m in p.state.items()}
        rows = []
        for s in self.run.trajectory:
            x = {c: mans[c].codec.decode(v) for c, v in s["state"].items()}
            rows.append(position_of(p, x))
        return np.array(rows)

    def component(self, name: str) -> np.ndarray:
        """A state component's wire value over the trajectory, one row per sample."""
        return np.array([np.ravel(s["state"][name]) for s in self.run.trajectory], float)

    @property
    def tick_ms(self) -> np.ndarray:
        return np.array([t.ms for t in self.run.ticks])

    @property
    def errors(self) -> np.ndarray:
        return np.array(self.run.tracking_errors)

    @property
    def clearances(self) -> np.ndarray:
        return np.array(self.run.clearances)

    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.errors**2)))


def problem(name: str, edit: Callable[[dict], None] | None = None) -> Problem:
    """problems/<name>.yaml, optionally edited as a dict first (the way bench.scenarios sweeps)."""
    data = yaml.safe_load((ROOT / "problems" / f"{name}.yaml").read_text())
    if edit is not None:
        edit(data)
    return Problem.model_validate(data)


def with_barrier(name: str, param: str, value: float) -> Problem:
    """problems/<name>.yaml with its cbf/vcbf factor's `param` set to `value`."""

    def edit(data: dict) -> None:
        next(f for f in data["factors"] if f["type"] in ("cbf", "vcbf"))[param] = value

    return problem(name, edit)


def execute(job: Job, progress: Callable[[], None] | None = None) -> Result:
    control = CONTROLLERS[job.controller](job.problem)
    result = Result(job, Run(job.key))
    last: list[np.ndarray | None] = [None]

    def recorded(state: dict, t: float):
        # graphmpc's controller adds a fourth element, called after the timing (its figures,
        # and the next tick's preparation for graphmpc-rti): passed on
        out = control(state, t)
        u, iterations, status = out[:3]
        applied = u if u is not None and status in OK else last[0]
        if applied is not None:
            last[0] = np.asarray(applied, float)
        result.controls.append(last[0] if last[0] is not None else np.full(_dim(job), np.nan))
        return out

    result.run = run(job.problem, recorded, job.key, job.ticks, progress, job.plant)
    return result


def _dim(job: Job) -> int:
    return sum(c.dim for c in job.problem.controls.values())
