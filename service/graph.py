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

from collections.abc import Iterator
from contextlib import contextmanager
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


@dataclass(eq=False)
class Point:
    """A point of the horizon as the kernel reads it (per component its data columns, and the
    controls): what the chain solver's iterates are, in place of gtsam Values."""

    columns: list[np.ndarray]
    controls: np.ndarray


class HeldStep:
    """A step that sits in the retraction kernel's tangent inputs, where the Riccati forward
    pass wrote it (`dx`: nx x N+1, components stacked; `du`: m x N); the line search scales it
    instead of copying it out."""

    def __init__(self, dx: np.ndarray, du: np.ndarray, dims: list[int]):
        self.dx, self.du, self.dims = dx, du, dims
        self.scale = 1.0

    def flat(self) -> np.ndarray:
        """The scaled step in CompiledProblem.delta_keys order (component by component, then
        the controls; each variable's tangent per step)."""
        parts, at = [], 0
        for d in self.dims:
            parts.append(self.dx[at : at + d].ravel(order="F"))
            at += d
        parts.append(self.du.ravel(order="F"))
        return self.scale * np.concatenate(parts)


class Batch:
    """While armed, the compiled callbacks hand out the kernel's rows; disarmed they evaluate
    their own step (for gtsam's optimisers and any other caller). Only CompiledProblem arms it,
    for the length of one linearisation at the point its kernel holds (`kernel_rows`)."""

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
    # the stage rows held exactly (the dynamics family's, steps 0..N-1), None: every row weighed
    exact: slice | None = None
    # The point (gtsam Values or Point) the kernel's buffers were last evaluated at, None if none
    # a caller may name: written by prepare*, forget, nothing else; compared by identity.
    held: object | None = field(default=None, init=False, repr=False)
    # per component, its keys over the steps (made once: values_from runs every tick)
    _keys: list[list[int]] = field(init=False, repr=False)
    _control_set: set[int] = field(init=False, repr=False)
    _component_of: dict[int, str] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._keys = [[k[c] for k in self.state_keys] for c in self.problem.state]
        self._control_set = set(self.control_keys)
        self._component_of = {key: c for keys in self.state_keys for c, key in keys.items()}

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

    def prepare(self, values: gtsam.Values | Point) -> None:
        """Evaluate every compiled family at `values`; the kernel then holds `values`."""
        if isinstance(values, Point):
            self.prepare_columns(values.columns, values.controls, values)
            return
        self.program.read(values, self.state_keys, self.control_keys)
        self.program.evaluate()
        self.held = values

    def prepare_columns(
        self, columns: list[np.ndarray], controls: np.ndarray, point: object | None = None
    ) -> None:
        """As `prepare` at the point these kernel columns and controls describe; `point` is that
        point as the caller will name it (gtsam Values or Point; None: none)."""
        for buf, col in zip(self.program.columns, columns, strict=True):
            buf[...] = col
        self.program.controls[...] = controls
        self.program.evaluate()
        self.held = point

    def hold(self, values: gtsam.Values | Point) -> None:
        """`prepare(values)` unless the kernel holds `values` already."""
        if self.held is not values:
            self.prepare(values)

    def forget(self) -> None:
        """The kernel's rows are no longer those of a point a caller holds (they were edited)."""
        self.held = None

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """gtsam's linearisation at `values`, which the kernel must hold: the compiled factors
        hand out the kernel's rows and blocks instead of evaluating their steps again."""
        if self.held is not values:
            raise ValueError("linearize: the kernel does not hold these values (prepare them)")
        with self.kernel_rows():
            return self.graph.linearize(values)

    @contextmanager
    def kernel_rows(self) -> Iterator[None]:
        """Within: the compiled factors hand out the kernel's rows at the point it holds (gtsam
        callers that evaluate the graph at exactly that point); after: each evaluates its own."""
        self.batch.armed = True
        try:
            yield
        finally:
            self.batch.armed = False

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

    def variable_dim(self, key: int) -> int:
        """The tangent dimension of the variable with this key."""
        if key in self._control_set:
            return self.problem.control_dim
        return self.manifolds[self._component_of[key]].dim

    def point(self) -> Point:
        """The kernel's point now, copied."""
        return Point(*self.snapshot())

    def prepare_step(
        self,
        base: tuple[list[np.ndarray], np.ndarray],
        delta: HeldStep | np.ndarray | gtsam.VectorValues,
        point: object | None = None,
    ) -> object:
        """As `prepare(values.retract(delta))` for the `values` of `base = snapshot()`: the
        columns retracted by the generated kernel (each group's own ⊞) into the factor
        kernel's inputs, then evaluated; two native calls. `delta`: the HeldStep the Riccati
        recursion left in the retraction's inputs, or a flat step in delta_keys order, or gtsam
        VectorValues. The kernel then holds `point` (that retracted point as the caller names
        it), or without one a Point copy of its columns; returned."""
        prog = self.program
        k = prog.retract_kernel
        n = len(base[0])
        for buf, col in zip(k.inputs, base[0], strict=False):
            np.copyto(buf, col)
        np.copyto(k.inputs[n], base[1])
        if isinstance(delta, HeldStep):
            scale = delta.scale
        else:
            flat = delta if isinstance(delta, np.ndarray) else delta.vector(self.delta_keys)
            dx, du = k.inputs[n + 1], k.inputs[n + 2]
            at, row = 0, 0
            for man in self.manifolds.values():
                size = man.dim * (self.steps + 1)
                dx[row : row + man.dim] = flat[at : at + size].reshape(-1, man.dim).T
                at, row = at + size, row + man.dim
            du[...] = flat[at:].reshape(-1, du.shape[0]).T
            scale = 1.0
        k.inputs[n + 3][0, 0] = scale
        k()
        prog.evaluate()
        self.held = self.point() if point is None else point
        return self.held

    def measure(self) -> tuple[float, float]:
        """(cost, l1 defect) at the kernel's point, from one call of the generated measure
        kernel over its rows and controls: the cost 0.5 Σ‖r‖²_Σ over the weighed rows (the
        control rate's from the controls); the rows held exactly (the dynamics) are not a cost
        but the defect, Σ|r| over them (the merit's penalty term; `largest_defect` its max)."""
        k = self.program.measure_kernel
        k()
        return float(k.outputs[0][0, 0]), float(k.outputs[1][0, 0])

    def largest_defect(self) -> float:
        """The largest |row| held exactly (the dynamics defect in tangent units) over every step,
        at the point the kernel was last evaluated at; NaN if any is, 0 without such rows."""
        if self.exact is None:
            return 0.0
        rows = self.program.residual[self.exact, : self.steps]
        return float(np.abs(rows).max()) if rows.size else 0.0


def _diagonal(sigma: float | list[float], n: int) -> gtsam.noiseModel.Base:
    if isinstance(sigma, list):
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    return gtsam.noiseModel.Isotropic.Sigma(n, float(sigma))


def _stage_noise(program: Program, k: int) -> gtsam.noiseModel.Base:
    """Step k's stage noise: its rows come whitened from the kernel (unit weight), except the
    rows held exactly (the dynamics), which gtsam's constrained model makes equalities: its
    elimination (weighted Gram-Schmidt, as gtsam's SQP does) satisfies them exactly in every
    step instead of trading them against the other rows."""
    stage = program.step_rows[k]
    sigmas = np.ones(stage.stop - stage.start)
    for i, fam in enumerate(program.families):
        if fam.exact and k in fam.steps:
            at = program.offsets[i] - stage.start
            sigmas[at : at + fam.rows] = 0.0
    if sigmas.all():
        return gtsam.noiseModel.Unit.Create(sigmas.size)
    return gtsam.noiseModel.Constrained.MixedSigmas(1000.0, sigmas)  # gtsam's default mu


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
                return man.to_data(man.gtsam.point(man.gtsam.at(values, keys[v])))

            r, J = program.stage_at(k, column)
        if H is not None:
            for a, block in enumerate(J):
                H[a] = block
        return r

    return error


def compile_problem(problem: Problem, backend: str = "auto", keys_from: int = 0) -> CompiledProblem:
    """The problem's graph; `keys_from`: the first symbol index of its variables (step k's
    is keys_from + k), so several problems' graphs can share one gtsam graph with keys apart
    (bench/fleet_graph.py)."""
    N = problem.horizon.steps
    program = Program(problem, backend=backend)
    graph = gtsam.NonlinearFactorGraph()
    catalogue: list[NamedFactor] = []
    batch = Batch()

    comps = list(problem.state)
    mans = {c: manifold(m) for c, m in problem.state.items()}
    sym = {c: _SYMBOLS[i] for i, c in enumerate(comps)}
    state_keys = [{c: gtsam.symbol(sym[c], keys_from + k) for c in comps} for k in range(N + 1)]
    control_keys = [gtsam.symbol("u", keys_from + k) for k in range(N)]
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
        graph.add(gtsam.CustomFactor(_stage_noise(program, k), list(keys.values()), cb))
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
            identity.insert(key, mans[c].gtsam.value(mans[c].identity()))
    for key in control_keys:
        identity.insert(key, np.zeros(m))
    exact = None
    for i, fam in enumerate(program.families):
        if fam.exact:
            exact = slice(program.offsets[i], program.offsets[i] + fam.rows)
    return CompiledProblem(
        exact=exact,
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
