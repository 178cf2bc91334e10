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
from service.factors.noise import diagonal
from service.models import RigidBodyModel, make_model

# one symbol character per component kind; controls use 'u'
_SYMBOLS = "abcdefghijklmnopqrstvwxyz"


@dataclass
class NamedFactor:
    """A catalogue entry: the factor's name and where it sits in the graph.

    Several entries may share one graph factor (every obstacle's CBF row at a step); `row` is
    the entry's first residual row in it. Batched entries also name their family's row and the
    whitening (sqrt information, or 1/sigma) that turns it into a whitened residual.
    """

    name: str
    kind: str
    step: int
    index: int  # position in the NonlinearFactorGraph
    row: int = 0
    family: object | None = None
    family_row: int | slice = 0
    whiten: object = None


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

    def add(factor, name: str, kind: str, step: int, cache=None, whiten=None) -> int:
        graph.add(factor)
        idx = graph.size() - 1
        entry = NamedFactor(name, kind, step, idx)
        if cache is not None:
            entry.family, entry.family_row, entry.whiten = cache[1], cache[2], whiten
        catalogue.append(entry)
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
            names = spec.obstacles or list(by_name)
            if not names:
                continue
            slots = {}
            for name in names:
                # one slot set per (obstacle, factor family): margins may differ
                slots[name] = [
                    barrier.ObstacleSlot(by_name[name].radius, spec.margin) for _ in range(N + 1)
                ]
                obstacle_slots.setdefault(name, []).extend(slots[name])
            cylinder = {n: by_name[n].shape == "cylinder" for n in names}
            gamma = getattr(spec, "gamma", 0.0)
            is_cbf = isinstance(spec, CbfFactor)
            family = cbf_rows if is_cbf else vcbf_rows
            # every obstacle's row at a step shares that step's variables: one factor per step
            # holds them all, so n obstacles cost one Python callback per linearisation, not n
            noise = gtsam.noiseModel.Isotropic.Sigma(len(names), spec.sigma)
            for k in range(1, N + 1) if is_cbf else range(N):
                rows = [(slots[n][k], spec.alpha, gamma, cylinder[n]) for n in names]
                first = [family.add_row(k, *row) for row in rows][0]
                cache = (batch, family, slice(first, first + len(names)))
                keys = state_keys[k]
                if is_cbf:
                    f = barrier.distance_cbf(keys["p"], keys["v"], rows, noise, cache)
                else:
                    f = barrier.vcbf(model, keys, control_keys[k], rows, noise, cache)
                graph.add(f)
                idx = graph.size() - 1
                for i, n in enumerate(names):
                    catalogue.append(
                        NamedFactor(
                            f"{spec.type}[{n}][{k}]",
                            spec.type,
                            k,
                            idx,
                            row=i,
                            family=family,
                            family_row=first + i,
                            whiten=1.0 / spec.sigma,
                        )
                    )
        elif isinstance(spec, GeofenceFactor):
            planes = []
            for hs in problem.geofence.halfspaces():  # type: ignore[union-attr]
                n = np.array(hs.normal, float)
                planes.append((n, hs.offset - spec.margin * float(np.linalg.norm(n))))
            # as for obstacles: every plane's row at a step in one factor
            noise = gtsam.noiseModel.Isotropic.Sigma(len(planes), spec.sigma)
            for k in range(1, N + 1):
                keys = state_keys[k]
                graph.add(barrier.geofence_cbf(keys["p"], keys["v"], planes, spec.alpha, noise))
                idx = graph.size() - 1
                for j in range(len(planes)):
                    catalogue.append(NamedFactor(f"geofence[{j}][{k}]", "geofence", k, idx, row=j))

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
        hinge_kinds={"cbf", "vcbf", "geofence", "control_bounds"},
    )
