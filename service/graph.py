"""Problem -> CompiledProblem: the factor graph is built once; per solve only values change.

Variables: one gtsam variable per state component per step (its manifold's gtsam type) and one
Vector per control step holding the controls stacked in the file's order. Factors that carry
per-solve data (x_0 prior, reference and control-reference targets) are gtsam C++ priors replaced
in place each solve; every compiled family (dynamics, barriers, bounds, user expressions) is one
CustomFactor per step whose callback hands out the rows the program's kernel computed for all
steps at once, and whose per-solve data (obstacle predictions, times) sit in the kernel's
parameter buffers, so the graph's structure never changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from schemas.problem import (
    ControlRateFactor,
    ControlReferenceFactor,
    Problem,
    ReferenceFactor,
    TerminalFactor,
)
from service.compiler.families import Var
from service.compiler.program import Program
from service.manifolds import Manifold, manifold

# one symbol character per state component; controls use 'u'
_SYMBOLS = "abcdefghijklmnopqrstvwxyz"
HINGE_KINDS = {"cbf", "vcbf", "geofence", "control_bounds", "inequality", "barrier"}


@dataclass
class NamedFactor:
    """A catalogue entry: the factor's name and where it sits in the graph.

    Several entries may share one graph factor (every obstacle's CBF row at a step); a compiled
    entry names its family, its step (the column in the stage arrays) and its stage rows.
    """

    name: str
    kind: str
    step: int
    index: int  # position in the NonlinearFactorGraph
    family: int | None = None
    column: int = 0
    rows: slice = field(default_factory=lambda: slice(0, 0))


@dataclass
class PriorSlot:
    """A replaceable C++ prior: rebuilt with a new target each solve."""

    index: int
    manifold: Manifold
    key: int
    noise: gtsam.noiseModel.Base


class Batch:
    """While armed, the compiled callbacks hand out the kernel's rows; disarmed they evaluate
    their own step (for gtsam's optimisers and any other caller)."""

    def __init__(self) -> None:
        self.armed = False


@dataclass
class CompiledProblem:
    problem: Problem
    program: Program
    graph: gtsam.NonlinearFactorGraph
    state_keys: list[dict[str, int]]  # per step: component -> key
    control_keys: list[int]
    catalogue: list[NamedFactor]
    initial_priors: dict[str, PriorSlot]
    reference_priors: list[dict[str, PriorSlot]]  # per step k (1..N), may be empty
    control_priors: list[PriorSlot]
    batch: Batch
    native: gtsam.NonlinearFactorGraph  # the C++ factors alone (priors, rate), for the cost
    native_index: dict[int, int]  # graph index -> index in `native`
    hinge_kinds: set[str] = field(default_factory=lambda: set(HINGE_KINDS))

    @property
    def steps(self) -> int:
        return self.problem.horizon.steps

    @property
    def manifolds(self) -> dict[str, Manifold]:
        return self.program.model.manifolds

    def factor_names(self) -> list[str]:
        return list(self.grouped())

    def grouped(self) -> dict[str, list[NamedFactor]]:
        """Names that report one residual for several gtsam factors (reference per component)."""
        out: dict[str, list[NamedFactor]] = {}
        for f in self.catalogue:
            out.setdefault(f.name, []).append(f)
        return out

    def prepare(self, values: gtsam.Values) -> None:
        """Evaluate every compiled family at `values` and arm the callbacks."""
        self.program.read(values, self.state_keys, self.control_keys)
        self.program.evaluate()
        self.batch.armed = True

    def cost(self, values: gtsam.Values) -> float:
        """0.5 Σ‖r‖²_Σ at `values`, after `prepare(values)`: the compiled families' part from the
        kernel's rows in one pass, the C++ factors' from gtsam, no Python callback at all."""
        r = self.program.residual  # already whitened
        return self.native.error(values) + 0.5 * float(np.einsum("ij,ij->", r, r))

    def replace(self, index: int, factor: gtsam.NonlinearFactor) -> None:
        """Swap the C++ factor at graph position `index` (a prior's new target)."""
        self.graph.replace(index, factor)
        self.native.replace(self.native_index[index], factor)


def _diagonal(sigma: float | list[float], n: int) -> gtsam.noiseModel.Base:
    if isinstance(sigma, list):
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    return gtsam.noiseModel.Isotropic.Sigma(n, float(sigma))


def _callback(batch: Batch, program: Program, k: int, mans: dict, keys: dict):
    """The CustomFactor callback of step k's stage (every family's rows at that step); `keys`
    maps each of the stage's variables to its gtsam key."""
    err, blocks = program.stage_blocks(k)

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        if batch.armed:
            if H is not None:
                for a, block in enumerate(blocks):
                    H[a] = block
            return err

        def column(v) -> np.ndarray:
            if v.component is None:
                return values.atVector(keys[Var(None)])
            man = mans[v.component]
            return man.to_data(man.from_gtsam(man.at(values, keys[v])))

        r, J = program.stage_at(k, column)
        if H is not None:
            for a, block in enumerate(J):
                H[a] = block
        return r

    return error


def compile_problem(problem: Problem, backend: str = "auto") -> CompiledProblem:
    N = problem.horizon.steps
    program = Program(problem, backend=backend)
    graph = gtsam.NonlinearFactorGraph()
    catalogue: list[NamedFactor] = []
    batch = Batch()

    def add(factor, name: str, kind: str, step: int) -> int:
        graph.add(factor)
        idx = graph.size() - 1
        catalogue.append(NamedFactor(name, kind, step, idx))
        return idx

    comps = list(problem.state)
    mans = {c: manifold(m) for c, m in problem.state.items()}
    sym = {c: _SYMBOLS[i] for i, c in enumerate(comps)}
    state_keys = [{c: gtsam.symbol(sym[c], k) for c in comps} for k in range(N + 1)]
    control_keys = [gtsam.symbol("u", k) for k in range(N)]
    m = problem.control_dim

    # x_0 prior (P_0 of eq. 8)
    initial_priors = {}
    for c in comps:
        man = mans[c]
        noise = gtsam.noiseModel.Isotropic.Sigma(man.dim, problem.solver.initial_sigma)
        key = state_keys[0][c]
        idx = add(man.prior(key, man.identity(), noise), "initial", "initial", 0)
        initial_priors[c] = PriorSlot(idx, man, key, noise)

    # every compiled family's rows at a step in one factor (a stage): one callback per step
    for k in range(N + 1):
        variables = program.step_vars[k]
        if not variables:
            continue
        keys = {
            v: control_keys[k] if v.component is None else state_keys[k + v.offset][v.component]
            for v in variables
        }
        cb = _callback(batch, program, k, mans, keys)
        unit = gtsam.noiseModel.Unit.Create(program.stage_rows)
        graph.add(gtsam.CustomFactor(unit, list(keys.values()), cb))
        idx = graph.size() - 1
        for i, fam in enumerate(program.families):
            if k not in fam.steps:
                continue
            offset = program.offsets[i]
            for template, rows in fam.names:
                stage = slice(offset + rows.start, offset + rows.stop)
                catalogue.append(NamedFactor(template.format(k=k), fam.kind, k, idx, i, k, stage))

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
            man = mans[c]
            noise = _diagonal(s, man.dim)
            key = state_keys[k][c]
            idx = add(man.prior(key, man.identity(), noise), name, kind, k)
            reference_priors[k][c] = PriorSlot(idx, man, key, noise)

    # control reference and rate (13): gtsam's own C++ factors
    control_priors: list[PriorSlot] = []
    cref: ControlReferenceFactor | None = problem.factor("control_reference")
    vector = manifold(f"R{m}")
    if cref is not None:
        noise = _diagonal(cref.sigma, m)
        for k in range(N):
            idx = add(
                gtsam.PriorFactorVector(control_keys[k], np.zeros(m), noise),
                f"control_reference[{k}]",
                "control_reference",
                k,
            )
            control_priors.append(PriorSlot(idx, vector, control_keys[k], noise))
    rate: ControlRateFactor | None = problem.factor("control_rate")
    if rate is not None:
        noise = _diagonal(rate.sigma, m)
        for k in range(1, N):
            f = gtsam.BetweenFactorVector(control_keys[k - 1], control_keys[k], np.zeros(m), noise)
            add(f, f"control_rate[{k}]", "control_rate", k)

    native = gtsam.NonlinearFactorGraph()
    native_index = {}
    compiled_at = {f.index for f in catalogue if f.family is not None}
    for i in range(graph.size()):
        if i not in compiled_at:
            native_index[i] = native.size()
            native.add(graph.at(i))
    return CompiledProblem(
        problem=problem,
        native=native,
        native_index=native_index,
        program=program,
        graph=graph,
        state_keys=state_keys,
        control_keys=control_keys,
        catalogue=catalogue,
        initial_priors=initial_priors,
        reference_priors=reference_priors,
        control_priors=control_priors,
        batch=batch,
    )
