"""One problem compiled: its families, and one native kernel that evaluates every family at
every step in a single call per Gauss–Newton iteration.

The kernel reads each state component's columns for steps 0..N, the controls for 0..N-1 and
every family's per-step parameters, and writes every family's residual rows and Jacobian blocks
into preallocated arrays; the gtsam callbacks only hand those out. The same library holds each
family's single-step function (for callers outside the solver's own loop) and the model's
continuous dynamics and discrete step (warm starts, the bench plant).
"""

from __future__ import annotations

import hashlib
import time

import casadi as ca
import gtsam
import numpy as np

from schemas.problem import (
    BarrierFactor,
    CbfFactor,
    ControlBoundsFactor,
    DynamicsFactor,
    ExpressionFactor,
    GeofenceFactor,
    InequalityFactor,
    Problem,
    VcbfFactor,
)
from service.compiler import kernels
from service.compiler.families import Builder, Family
from service.compiler.model import SymbolicModel


class Program:
    def __init__(self, problem: Problem, backend: str = "auto"):
        start = time.perf_counter()
        self.problem = problem
        self.N = problem.horizon.steps
        self.model = model = SymbolicModel(problem)
        self.families = self._families(Builder(problem, model))
        tag = hashlib.sha256(problem.model_dump_json().encode()).hexdigest()[:10]
        self._prefix = f"gm{tag}"
        functions = [self._all(), self._continuous(), self._discrete()]
        for i, f in enumerate(self.families):
            functions.append(_renamed(f.fn, self._single(i)))
        self.library = kernels.build(functions, backend=backend)  # type: ignore[arg-type]
        self.kernel = self.library[f"{self._prefix}_all"]
        self.f_kernel = self.library[f"{self._prefix}_f"]
        self.step_kernel = self.library[f"{self._prefix}_step"]
        self.singles = [self.library[self._single(i)] for i in range(len(self.families))]
        self.compile_seconds = time.perf_counter() - start
        comps = list(problem.state)
        self.columns = self.kernel.inputs[: len(comps)]  # per component: data x (N+1)
        self.controls = self.kernel.inputs[len(comps)]  # m x N
        self.params: list[np.ndarray | None] = []
        j = len(comps) + 1
        for f in self.families:
            if f.params:
                self.params.append(self.kernel.inputs[j])
                j += 1
            else:
                self.params.append(None)
        # per family: residual (rows x n) and one Jacobian block array per variable
        self.residuals: list[np.ndarray] = []
        self.jacobians: list[list[np.ndarray]] = []
        k = 0
        for f in self.families:
            self.residuals.append(self.kernel.outputs[k])
            self.jacobians.append(self.kernel.outputs[k + 1 : k + 1 + len(f.variables)])
            k += 1 + len(f.variables)
        self._components = comps
        self._mans = [model.manifolds[c] for c in comps]
        self.dims = {}
        for f in self.families:
            self.dims[id(f)] = [
                model.m if v.component is None else model.manifolds[v.component].dim
                for v in f.variables
            ]

    # ---------------------------------------------------------------- building
    def _single(self, i: int) -> str:
        return f"{self._prefix}_f{i}_{self.families[i].kind}"

    def _families(self, b: Builder) -> list[Family]:
        out = []
        for spec in self.problem.factors:
            if isinstance(spec, DynamicsFactor):
                out.append(b.dynamics(spec))
            elif isinstance(spec, ControlBoundsFactor):
                out.append(b.control_bounds(spec))
            elif isinstance(spec, CbfFactor | VcbfFactor):
                fam = b.obstacles(spec)
                if fam is not None:
                    out.append(fam)
            elif isinstance(spec, GeofenceFactor):
                out.append(b.geofence(spec))
            elif isinstance(spec, ExpressionFactor | InequalityFactor | BarrierFactor):
                out.append(b.generic(spec))
        return out

    def _all(self) -> ca.Function:
        N, model = self.N, self.model
        X = {c: ca.MX.sym(c, m.data, N + 1) for c, m in model.manifolds.items()}
        U = ca.MX.sym("u", model.m, N)
        ins = [*X.values(), U]
        outs = []
        for i, f in enumerate(self.families):
            n, a = len(f.steps), f.steps.start
            args = []
            for v in f.variables:
                if v.component is None:
                    args.append(U[:, a : a + n])
                else:
                    lo = a + v.offset
                    args.append(X[v.component][:, lo : lo + n])
            P = ca.MX.sym(f"p{i}", f.params, n)
            if f.params:
                ins.append(P)
            args.append(P)
            outs.extend(f.fn.map(n)(*args))
        return ca.Function(f"{self._prefix}_all", ins, outs)

    def _continuous(self) -> ca.Function:
        model = self.model
        cols = model.columns("x")
        u, t = ca.SX.sym("u", model.m), ca.SX.sym("t")
        f = model.f(model.points(cols), u, t)
        return ca.Function(f"{self._prefix}_f", [*cols.values(), u, t], list(f.values()))

    def _discrete(self) -> ca.Function:
        model = self.model
        cols = model.columns("x")
        u, t = ca.SX.sym("u", model.m), ca.SX.sym("t")
        nxt = model.step(model.points(cols), u, t, self.problem.horizon.dt)
        outs = [model.manifolds[c].sym_data(nxt[c]) for c in cols]
        return ca.Function(f"{self._prefix}_step", [*cols.values(), u, t], outs)

    # --------------------------------------------------------------- numerics
    def read(self, values: gtsam.Values, state_keys: list[dict[str, int]], ukeys: list[int]):
        for c, m, buf in zip(self._components, self._mans, self.columns, strict=True):
            m.read(values, [k[c] for k in state_keys], buf)
        U = self.controls
        for j, key in enumerate(ukeys):
            U[:, j] = values.atVector(key)

    def evaluate(self) -> None:
        self.kernel()

    def continuous(self, x: dict[str, np.ndarray], u: np.ndarray, t: float) -> dict:
        """Tangent velocity of every component at numeric point x (the plant's right side)."""
        k = self.f_kernel
        for i, (c, m) in enumerate(zip(self._components, self._mans, strict=True)):
            k.inputs[i][:, 0] = m.to_data(x[c])
        k.inputs[-2][:, 0] = u
        k.inputs[-1][0, 0] = t
        k()
        return {c: k.outputs[i][:, 0].copy() for i, c in enumerate(self._components)}

    def step(self, x: dict[str, np.ndarray], u: np.ndarray, t: float) -> dict:
        """x_{k+1} = the model's discrete step (its integrator) from numeric point x."""
        k = self.step_kernel
        for i, (c, m) in enumerate(zip(self._components, self._mans, strict=True)):
            k.inputs[i][:, 0] = m.to_data(x[c])
        k.inputs[-2][:, 0] = u
        k.inputs[-1][0, 0] = t
        k()
        return {
            c: m.from_data(k.outputs[i][:, 0])
            for i, (c, m) in enumerate(zip(self._components, self._mans, strict=True))
        }

    def single(self, i: int, columns: list[np.ndarray], params: np.ndarray | None):
        """Family i at one step, from its variables' columns: (residual, Jacobian blocks)."""
        k = self.singles[i]
        for buf, col in zip(k.inputs, columns, strict=False):
            buf[:, 0] = col
        if params is not None and self.families[i].params:
            k.inputs[-1][:, 0] = params
        k()
        return k.outputs[0][:, 0], k.outputs[1:]


def _renamed(fn: ca.Function, name: str) -> ca.Function:
    return ca.Function(name, fn.sx_in(), fn.call(fn.sx_in()))
