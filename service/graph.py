"""Problem -> CompiledProblem: the factor graph is built once; per solve only values change.

Variables: one gtsam variable per state component per step (its manifold's gtsam type) and one
Vector per control step holding the controls stacked in the file's order. Every compiled family
(priors on x_0, the reference and the control reference, dynamics, barriers, bounds, user
expressions) contributes its rows at a step to that step's one CustomFactor (a *stage*), whose
callback hands out the rows the program's kernel computed for all steps at once; per-solve data
(x_0, reference targets, obstacle predictions, times) sit in the kernel's parameter buffers, so
the graph's structure never changes. The control rate, constant, is gtsam's own C++ factor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from schemas.problem import (
    ControlRateFactor,
    Problem,
)
from service.compiler.families import Var
from service.compiler.program import Program
from service.manifolds import Manifold, manifold

# one symbol character per state component; controls use 'u'
_SYMBOLS = "abcdefghijklmnopqrstvwxyz"


@dataclass
class NamedFactor:
    """A catalogue entry: the factor's name and where it sits in the graph.

    Several entries may share one graph factor (every obstacle's CBF row at a step); a compiled
    entry names its family and its rows in the step's factor (its step is its column in the
    kernel's stage arrays).
    """

    name: str
    kind: str
    step: int
    index: int  # position in the NonlinearFactorGraph
    family: int | None = None
    rows: slice = field(default_factory=lambda: slice(0, 0))  # its rows in the graph factor
    block: slice = field(default_factory=lambda: slice(0, 0))  # its family's rows there
    hard: bool = False  # hard: true, enforced by augmented Lagrangian (its family's `hard`)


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
    batch: Batch
    native: gtsam.NonlinearFactorGraph  # the C++ factors alone (control rate), for the cost
    delta_keys: list[int]  # every key, component by component then the controls: a step's order
    identity: gtsam.Values  # every variable at its identity (values_from retracts from here)
    # per component, its keys over the steps (made once: values_from runs every tick)
    _keys: list[list[int]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._keys = [[k[c] for k in self.state_keys] for c in self.problem.state]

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

    def prepare_columns(self, columns: list[np.ndarray], controls: np.ndarray) -> None:
        """As `prepare` at the point these kernel columns and controls describe."""
        for buf, col in zip(self.program.columns, columns, strict=True):
            buf[...] = col
        self.program.controls[...] = controls
        self.program.evaluate()
        self.batch.armed = True

    def values_from(self, columns: list[np.ndarray], controls: np.ndarray) -> gtsam.Values:
        """gtsam Values from kernel columns (per component, data x N+1) and controls (m x N):
        identity ⊞ Log(X) in one C++ `retract` instead of a typed `insert` per key (a Rot3
        insert alone costs ~9 µs through the Python wrapper)."""
        vv = gtsam.VectorValues()
        insert = vv.insert  # ~0.7 µs a key through the wrapper: the floor of this method
        for man, col, keys in zip(self.manifolds.values(), columns, self._keys, strict=True):
            for key, xi in zip(keys, man.coordinates(col), strict=True):
                insert(key, xi)
        for key, u in zip(self.control_keys, controls.T, strict=True):
            insert(key, u)
        return self.identity.retract(vv)

    def snapshot(self) -> tuple[list[np.ndarray], np.ndarray]:
        """Copies of the kernel's input columns (the point they were last filled at)."""
        return [c.copy() for c in self.program.columns], self.program.controls.copy()

    def prepare_step(self, base: tuple[list[np.ndarray], np.ndarray], delta) -> None:
        """As `prepare(values.retract(delta))` for the `values` of `base = snapshot()`, with the
        columns retracted in numpy instead of read back out of gtsam, one key at a time."""
        prog = self.program
        flat = delta.vector(self.delta_keys)
        at = 0
        for man, col, buf in zip(self.manifolds.values(), base[0], prog.columns, strict=True):
            n = man.dim * len(self.state_keys)
            man.retract_data(col, flat[at : at + n].reshape(-1, man.dim), buf)
            at += n
        np.add(base[1], flat[at:].reshape(-1, base[1].shape[0]).T, out=prog.controls)
        prog.evaluate()
        self.batch.armed = True

    def cost(self, values: gtsam.Values) -> float:
        """0.5 Σ‖r‖²_Σ at `values`, after `prepare(values)`: the compiled families' part from the
        kernel's rows in one pass, the C++ factors' from gtsam, no Python callback at all."""
        r = self.program.residual  # already whitened
        return self.native.error(values) + 0.5 * float(np.einsum("ij,ij->", r, r))


def _diagonal(sigma: float | list[float], n: int) -> gtsam.noiseModel.Base:
    if isinstance(sigma, list):
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    return gtsam.noiseModel.Isotropic.Sigma(n, float(sigma))


def _callback(batch: Batch, program: Program, k: int, mans: dict, keys: dict):
    """The CustomFactor callback of step k's stage (every family's rows at that step); `keys`
    maps each of the stage's variables to its gtsam key."""

    armed_rows, armed_blocks = program.stage_blocks(k)

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        if batch.armed:
            r, J = armed_rows, armed_blocks
        else:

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

    comps = list(problem.state)
    mans = {c: manifold(m) for c, m in problem.state.items()}
    sym = {c: _SYMBOLS[i] for i, c in enumerate(comps)}
    state_keys = [{c: gtsam.symbol(sym[c], k) for c in comps} for k in range(N + 1)]
    control_keys = [gtsam.symbol("u", k) for k in range(N)]
    m = problem.control_dim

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
        stage = program.step_rows[k]  # this factor's rows of the stage layout
        unit = gtsam.noiseModel.Unit.Create(stage.stop - stage.start)
        graph.add(gtsam.CustomFactor(unit, list(keys.values()), cb))
        idx = graph.size() - 1
        for i, fam in enumerate(program.families):
            if k not in fam.steps:
                continue
            at = program.offsets[i] - stage.start  # the family's first row in this factor
            block = slice(at, at + fam.rows)
            for template, rows in fam.names:
                here = slice(at + rows.start, at + rows.stop)
                name = template.format(k=k)
                entry = NamedFactor(name, fam.kind, k, idx, i, here, block, fam.hard)
                catalogue.append(entry)

    # control rate, eq. (13): gtsam's own C++ factor, constant from tick to tick
    native = gtsam.NonlinearFactorGraph()
    rate: ControlRateFactor | None = problem.factor("control_rate")
    if rate is not None:
        noise = _diagonal(rate.sigma, m)
        for k in range(1, N):
            f = gtsam.BetweenFactorVector(control_keys[k - 1], control_keys[k], np.zeros(m), noise)
            graph.add(f)
            native.add(f)
            catalogue.append(NamedFactor(f"control_rate[{k}]", "control_rate", k, graph.size() - 1))

    delta_keys = [k[c] for c in comps for k in state_keys] + list(control_keys)
    identity = gtsam.Values()
    for keys in state_keys:
        for c, key in keys.items():
            identity.insert(key, mans[c].to_gtsam(mans[c].identity()))
    for key in control_keys:
        identity.insert(key, np.zeros(m))
    return CompiledProblem(
        identity=identity,
        problem=problem,
        native=native,
        delta_keys=delta_keys,
        program=program,
        graph=graph,
        state_keys=state_keys,
        control_keys=control_keys,
        catalogue=catalogue,
        batch=batch,
    )
