"""Problem -> CompiledProblem: the factor graph is built once; per solve only values change.

Variables: one gtsam variable per state component per step (SO3 -> Rot3, R3 -> Point3/Vector,
SE3 -> Pose3) and one Vector per control step holding the controls stacked in the model's order.
Factors that carry per-solve data (x_0 prior, reference and control-reference targets) are gtsam
C++ priors replaced in place each solve; factors with Python callbacks (dynamics, CBFs, bounds)
read per-solve data from slots the solver rewrites, so the graph's structure never changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from schemas.problem import (
    CbfFactor,
    ControlBoundsFactor,
    ControlRateFactor,
    ControlReferenceFactor,
    DynamicsFactor,
    GeofenceFactor,
    Problem,
    ReferenceFactor,
    TerminalFactor,
    VcbfFactor,
    manifold_dim,
)
from service import batch as batching
from service.factors import barrier, control
from service.factors.dynamics import dynamics_factor, dynamics_noise
from service.factors.noise import diagonal, sigmas
from service.models import RigidBodyModel, make_model

# one symbol character per component kind; controls use 'u'
_SYMBOLS = "abcdefghijklmnopqrstvwxyz"


@dataclass
class NamedFactor:
    """A catalogue entry: the factor's name and where it sits in the graph."""

    name: str
    kind: str
    step: int
    index: int  # position in the NonlinearFactorGraph


@dataclass
class PriorSlot:
    """A replaceable C++ prior: rebuilt with a new target each solve."""

    index: int
    manifold: str
    key: int
    noise: gtsam.noiseModel.Base


@dataclass
class CompiledProblem:
    problem: Problem
    model: object
    graph: gtsam.NonlinearFactorGraph
    state_keys: list[dict[str, int]]  # per step: component -> key
    control_keys: list[int]
    catalogue: list[NamedFactor]
    initial_priors: dict[str, PriorSlot]
    reference_priors: list[dict[str, PriorSlot]]  # per step k (1..N), may be empty
    control_priors: list[PriorSlot]
    obstacle_slots: dict[str, list[barrier.ObstacleSlot]]  # per obstacle, per step 0..N
    batch: batching.Batch = field(default_factory=batching.Batch)
    # graph index -> (batched family, row, whitening): residual norms read from the batch
    batched: dict[int, tuple[object, int, object]] = field(default_factory=dict)
    hinge_kinds: set[str] = field(default_factory=set)

    @property
    def steps(self) -> int:
        return self.problem.horizon.steps

    def factor_names(self) -> list[str]:
        return list(self.grouped())

    def grouped(self) -> dict[str, list[NamedFactor]]:
        """Names that report one residual for several gtsam factors (reference per component)."""
        out: dict[str, list[NamedFactor]] = {}
        for f in self.catalogue:
            out.setdefault(f.name, []).append(f)
        return out


def compile_problem(problem: Problem) -> CompiledProblem:
    N = problem.horizon.steps
    dt = problem.horizon.dt
    model = make_model(problem.model)
    graph = gtsam.NonlinearFactorGraph()
    catalogue: list[NamedFactor] = []

    batched: dict[int, tuple[object, int, object]] = {}

    def add(factor, name: str, kind: str, step: int, cache=None, whiten=None) -> int:
        graph.add(factor)
        idx = graph.size() - 1
        catalogue.append(NamedFactor(name, kind, step, idx))
        if cache is not None:
            batched[idx] = (cache[1], cache[2], whiten)
        return idx

    comps = list(problem.state)
    sym = {c: _SYMBOLS[i] for i, c in enumerate(comps)}
    state_keys = [{c: gtsam.symbol(sym[c], k) for c in comps} for k in range(N + 1)]
    control_keys = [gtsam.symbol("u", k) for k in range(N)]
    m = problem.control_dim

    def placeholder(manifold: str):
        if manifold == "SO3":
            return gtsam.Rot3()
        if manifold == "SE3":
            return gtsam.Pose3()
        return np.zeros(manifold_dim(manifold))

    from service.factors.reference import prior

    # x_0 prior (P_0 of eq. 8)
    initial_priors = {}
    for c in comps:
        man = problem.state[c]
        noise = gtsam.noiseModel.Isotropic.Sigma(manifold_dim(man), problem.solver.initial_sigma)
        idx = add(prior(man, state_keys[0][c], placeholder(man), noise), "initial", "initial", 0)
        initial_priors[c] = PriorSlot(idx, man, state_keys[0][c], noise)

    # dynamics, eq. (10)
    dyn: DynamicsFactor = problem.factor("dynamics")
    dnoise = dynamics_noise(model, dyn, dt)
    batch = batching.Batch(state_keys, control_keys)
    rigid = isinstance(model, RigidBodyModel)
    fam = batch.add(batching.DynamicsFamily(model, state_keys, control_keys, dt)) if rigid else None
    for k in range(N):
        cache = (batch, fam, k) if rigid else None
        f = dynamics_factor(
            model, state_keys[k], control_keys[k], state_keys[k + 1], dt, dnoise, cache
        )
        add(f, f"dynamics[{k}]", "dynamics", k, cache, np.asarray(dnoise.R()))

    # reference, eq. (14), and terminal
    ref: ReferenceFactor | None = problem.factor("reference")
    term: TerminalFactor | None = problem.factor("terminal")
    reference_priors: list[dict[str, PriorSlot]] = [{} for _ in range(N + 1)]
    for k in range(1, N + 1):
        spec = term if (k == N and term is not None) else ref
        if spec is None:
            continue
        name = "terminal" if (k == N and term is not None) else f"reference[{k}]"
        kind = "terminal" if name == "terminal" else "reference"
        for c, s in spec.sigma.items():
            man = problem.state[c]
            noise = diagonal(s, manifold_dim(man))
            idx = add(prior(man, state_keys[k][c], placeholder(man), noise), name, kind, k)
            reference_priors[k][c] = PriorSlot(idx, man, state_keys[k][c], noise)

    # control reference, rate (13) and bounds (12)
    control_priors: list[PriorSlot] = []
    cref: ControlReferenceFactor | None = problem.factor("control_reference")
    if cref is not None:
        noise = diagonal(cref.sigma, m)
        for k in range(N):
            idx = add(
                gtsam.PriorFactorVector(control_keys[k], np.zeros(m), noise),
                f"control_reference[{k}]",
                "control_reference",
                k,
            )
            control_priors.append(PriorSlot(idx, f"R{m}", control_keys[k], noise))
    rate: ControlRateFactor | None = problem.factor("control_rate")
    if rate is not None:
        noise = diagonal(rate.sigma, m)
        for k in range(1, N):
            f = control.control_rate(control_keys[k - 1], control_keys[k], noise)
            add(f, f"control_rate[{k}]", "control_rate", k)
    bounds: ControlBoundsFactor | None = problem.factor("control_bounds")
    if bounds is not None:
        lo = np.concatenate(
            [
                np.array(c.min, float) if c.min else np.full(c.dim, -np.inf)
                for c in problem.controls.values()
            ]
        )
        hi = np.concatenate(
            [
                np.array(c.max, float) if c.max else np.full(c.dim, np.inf)
                for c in problem.controls.values()
            ]
        )
        noise = gtsam.noiseModel.Isotropic.Sigma(m, bounds.sigma)
        bfam = batch.add(batching.BoundsRows(control_keys, lo, hi))
        for k in range(N):
            cache = (batch, bfam, k)
            f = control.control_bounds(control_keys[k], lo, hi, noise, cache)
            add(f, f"control_bounds[{k}]", "control_bounds", k, cache, 1.0 / bounds.sigma)

    # barriers
    obstacle_slots: dict[str, list[barrier.ObstacleSlot]] = {}
    by_name = {o.name: o for o in problem.obstacles}
    cbf_rows = batch.add(batching.BarrierRows(False, None))
    vcbf_rows = batch.add(batching.BarrierRows(True, model)) if rigid else None

    for spec in problem.factors:
        if isinstance(spec, CbfFactor | VcbfFactor):
            noise = gtsam.noiseModel.Isotropic.Sigma(1, spec.sigma)
            for name in spec.obstacles or list(by_name):
                obs = by_name[name]
                # one slot set per (obstacle, factor family): margins may differ
                slots = [barrier.ObstacleSlot(obs.radius, spec.margin) for _ in range(N + 1)]
                obstacle_slots.setdefault(name, []).extend(slots)
                cyl = obs.shape == "cylinder"
                if isinstance(spec, CbfFactor):
                    for k in range(1, N + 1):
                        keys = state_keys[k]
                        row = cbf_rows.add_row(k, slots[k], spec.alpha, 0.0, cyl)
                        f = barrier.distance_cbf(
                            keys["p"],
                            keys["v"],
                            slots[k],
                            spec.alpha,
                            cyl,
                            noise,
                            (batch, cbf_rows, row),
                        )
                        add(
                            f, f"cbf[{name}][{k}]", "cbf", k, (batch, cbf_rows, row), 1 / spec.sigma
                        )
                else:
                    for k in range(N):
                        row = vcbf_rows.add_row(k, slots[k], spec.alpha, spec.gamma, cyl)
                        f = barrier.vcbf(
                            model,
                            state_keys[k],
                            control_keys[k],
                            slots[k],
                            spec.alpha,
                            spec.gamma,
                            cyl,
                            noise,
                            (batch, vcbf_rows, row),
                        )
                        cache = (batch, vcbf_rows, row)
                        add(f, f"vcbf[{name}][{k}]", "vcbf", k, cache, 1.0 / spec.sigma)
        elif isinstance(spec, GeofenceFactor):
            noise = gtsam.noiseModel.Isotropic.Sigma(1, spec.sigma)
            for j, hs in enumerate(problem.geofence.halfspaces()):  # type: ignore[union-attr]
                n = np.array(hs.normal, float)
                offset = hs.offset - spec.margin * float(np.linalg.norm(n))
                for k in range(1, N + 1):
                    keys = state_keys[k]
                    f = barrier.geofence_cbf(keys["p"], keys["v"], n, offset, spec.alpha, noise)
                    add(f, f"geofence[{j}][{k}]", "geofence", k)

    return CompiledProblem(
        problem=problem,
        model=model,
        graph=graph,
        state_keys=state_keys,
        control_keys=control_keys,
        catalogue=catalogue,
        initial_priors=initial_priors,
        reference_priors=reference_priors,
        control_priors=control_priors,
        obstacle_slots=obstacle_slots,
        batch=batch,
        batched=batched,
        hinge_kinds={"cbf", "vcbf", "geofence", "control_bounds"},
    )


def sigma_vector(spec: float | list[float], dim: int) -> np.ndarray:
    return sigmas(spec, dim)
