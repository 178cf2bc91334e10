"""What a factor family is, and the machinery that turns a residual expression into one.

A family's single-step function takes the kernel columns of the variables it connects, the step's
control vector (if it reads one) and its per-step parameters, and returns the residual rows and
one right-perturbation Jacobian per variable: J = ∂r/∂column · ∂column(X ⊞ δ)/∂δ at δ = 0.

A constraint family (control bounds, CBF, vCBF, geofence, inequality, barrier, and an equality
`expression`) is written as its constraint rows g (g <= 0, or g = 0): soft, each row is the hinge
max(g, 0) (g itself for an equality) weighted by the factor's sigma; `hard: true`, each row is the
augmented Lagrangian's s · max(g + μ, 0) (s · (g + μ)), with μ = λ/ρ and s = σ sqrt(ρ) per row
and step kernel parameters that service/augmented_lagrangian.py writes between iterations — the
same kernel, no Python per row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import casadi as ca
import gtsam
import numpy as np

from schemas.problem import Problem
from service.compiler.model import SymbolicModel
from service.compiler.params import ParamLayout

BIG = 1e20  # an absent bound: finite so no inf * 0 reaches a Jacobian


@dataclass(frozen=True)
class Var:
    """A variable of a family's step: a state component at step k + offset, or u_k (None)."""

    component: str | None
    offset: int = 0


@dataclass
class Family:
    kind: str  # initial, reference, terminal, control_reference, dynamics, control_bounds,
    # cbf, vcbf, geofence, expression, inequality, barrier
    steps: range
    variables: list[Var]
    rows: int
    fn: ca.Function  # (columns..., params) -> (r, J_1, ..., J_m)
    whiten: np.ndarray  # rows x rows, the noise model's sqrt information: whitened = whiten @ r
    names: list[tuple[str, slice]]  # per step: "{name}[k]" templates and their rows
    params: int = 0  # the parameters' size: layout.size
    layout: ParamLayout = field(default_factory=ParamLayout)  # their slots, by name
    # what the solver writes into the parameters: "", "time", "obstacles", "context",
    # "targets" (the columns of `targets`' reference points), "controls" (u_ref), "neighbours"
    param_kind: str = ""
    targets: list[str] = field(default_factory=list)
    obstacles: list[str] = field(default_factory=list)  # obstacle families: rows' obstacles
    margins: list[float] = field(default_factory=list)
    hinge: bool = False
    # hard: true (augmented Lagrangian): the layout's "al.mu" rows are μ = λ/ρ and "al.scale"
    # s = σ sqrt(ρ), per row; `equality` rows are g = 0, not g <= 0
    hard: bool = False
    equality: bool = False
    # rows every Gauss-Newton step holds exactly (linearised equalities, not weighed): the
    # dynamics unless `soft: true`
    exact: bool = False
    # a soft hinge with an L1 row (and that row's family): (w, delta) of its l1 option, w
    # times the family's cost scaling; the NLP baseline slacks such a hinge with this cost
    l1: tuple[float, float] | None = None
    # slots whose values are the problem's, the same at every step (a bound): written once
    # into the kernel's parameters (Program), so a problem differing only in them is one kernel
    constants: dict[str, np.ndarray] = field(default_factory=dict)


def _whitening(noise: gtsam.noiseModel.Base) -> np.ndarray:
    return np.asarray(noise.R())


def _sigmas(s: float | list[float], n: int) -> np.ndarray:
    return np.full(n, float(s)) if not isinstance(s, list) else np.asarray(s, dtype=float)


class FamilyBuilder:
    """The machinery every family builder shares (service/compiler/families.py's Builder).

    `augment=False` builds hard families without their multiplier parameters (flagged `hard`
    still): the IPOPT baseline, which enforces them as NLP constraints itself."""

    def __init__(self, problem: Problem, model: SymbolicModel, augment: bool = True):
        self.problem = problem
        self.model = model
        self.N = problem.horizon.steps
        self.dt = problem.horizon.dt
        self.augment = augment

    # --------------------------------------------------------------- machinery
    def _function(
        self,
        name: str,
        variables: list[Var],
        cols: dict[Var, ca.SX],
        u: ca.SX,
        params: ca.SX,
        r: ca.SX,
        lin: ca.SX | None = None,
    ) -> ca.Function:
        """(columns..., params) -> (r, J_1, ..., J_m); the Jacobians are those of `lin` when
        given (a hard row's gated linearisation, see _constraint), else of r."""
        ins, outs = [], [r]
        lin = r if lin is None else lin
        for v in variables:
            if v.component is None:
                ins.append(u)
                outs.append(ca.jacobian(lin, u))
            else:
                d = cols[v]
                ins.append(d)
                chart = self.model.chart_jacobian(v.component, d)
                outs.append(ca.mtimes(ca.jacobian(lin, d), chart))
        ins.append(params)
        return ca.Function(name, ins, [ca.densify(o) for o in outs])

    def _step_symbols(self, offsets: tuple[int, ...] = (0,)):
        cols = {off: self.model.columns(f"x{off}_") for off in offsets}
        u = ca.SX.sym("u", self.model.m)
        t = ca.SX.sym("t")
        return cols, u, t

    def _variables(self, r: ca.SX, cols: dict[int, dict[str, ca.SX]], u: ca.SX):
        """The variables r actually depends on, and their column symbols."""
        variables, by_var = [], {}
        for off, cs in cols.items():
            for c, d in cs.items():
                if ca.depends_on(r, d):
                    v = Var(c, off)
                    variables.append(v)
                    by_var[v] = d
        if ca.depends_on(r, u):
            variables.append(Var(None))
        return variables, by_var

    def cost_scaled(self, fam: Family) -> list[Family]:
        """acados' cost_scaling (`horizon.cost_scaling: dt`): a soft cost family's rows at the
        steps k < N weigh dt times (its whitening times sqrt(dt): sigma_eff = sigma /
        sqrt(dt)), its rows at k = N, the terminal step, as written; a family acting at both
        is split in two (same function, same names). The dynamics, x_0's prior, the terminal
        factor and hard rows are constraints or the terminal cost: never scaled."""
        if (
            self.problem.horizon.cost_scaling != "dt"
            or fam.hard
            or fam.kind in ("dynamics", "initial", "terminal")
        ):
            return [fam]
        out = []
        stages = range(fam.steps.start, min(fam.steps.stop, self.N))
        if len(stages):
            l1 = None if fam.l1 is None else (fam.l1[0] * self.dt, fam.l1[1])
            out.append(replace(fam, steps=stages, whiten=fam.whiten * math.sqrt(self.dt), l1=l1))
        if self.N in fam.steps:
            out.append(replace(fam, steps=range(self.N, self.N + 1)))
        return out

    def _steps(self, uses_u: bool, spec_steps: object = "all") -> range:
        N = self.N
        if spec_steps == "terminal":
            return range(N, N + 1)
        if isinstance(spec_steps, list):
            return range(spec_steps[0], spec_steps[1] + 1)
        return range(0, N) if uses_u else range(1, N + 1)

    def _family(
        self, kind, r, cols, u, layout: ParamLayout, steps, noise, names, lin=None, **extra
    ) -> Family:
        variables, by_var = self._variables(r if lin is None else ca.vertcat(r, lin), cols, u)
        if not variables:  # a constant residual still needs a variable for gtsam: x_k's first
            first = next(iter(cols[0]))
            variables, by_var = [Var(first, 0)], {Var(first, 0): cols[0][first]}
        params = layout.vector()
        fn = self._function(kind, variables, by_var, u, params, r, lin)
        return Family(
            kind=kind,
            steps=steps,
            variables=variables,
            rows=r.shape[0],
            fn=fn,
            whiten=_whitening(noise),
            names=names,
            params=layout.size,
            layout=layout,
            **extra,
        )

    def _constraint(
        self,
        kind: str,
        g: ca.SX,
        cols,
        u: ca.SX,
        layout: ParamLayout,
        steps: range | None,
        noise,
        names,
        hard: bool,
        equality: bool = False,
        soft: ca.SX | None = None,
        **extra,
    ) -> Family:
        """A constraint family from its rows g (g <= 0, or g = 0 if `equality`): soft, the hinge
        max(g, 0) (or `soft`, a row layout of its own); hard, the augmented-Lagrangian row
        s·max(g + μ, 0) (s·(g + μ)), μ and s the layout's slots "al.mu" and "al.scale", after
        its others. `steps` None: the default steps of a row that does or does not read u."""
        if steps is None:
            steps = self._steps(ca.depends_on(g, u))
        if not hard or not self.augment:
            r = soft if soft is not None and not hard else (g if equality else ca.fmax(g, 0))
            return self._family(
                kind, r, cols, u, layout, steps, noise, names, hinge=not equality, hard=hard,
                equality=equality, **extra
            )  # fmt: skip
        n = g.shape[0]
        mu, scale = layout.add("al.mu", n), layout.add("al.scale", n)
        shifted = g + mu
        r = scale * (shifted if equality else ca.fmax(shifted, 0))
        lin = None
        eps = self.problem.solver.constraint_lookahead
        if not equality and eps > 0:
            # the linearisation sees an inactive row within `eps` of its boundary as active (its
            # residual stays 0): a Gauss-Newton step otherwise ignores the rows that sit just
            # inside their boundary and steps across them (on multi_obstacle, 95 % of the rows
            # violated after a tick's first iteration, measured). Only J^T J changes, J^T r
            # does not (r = 0 there), so the fixed points (the solutions) stay the same.
            gate = ca.if_else(shifted > -eps, 1.0, 0.0)
            lin = scale * gate * shifted
        return self._family(
            kind, r, cols, u, layout, steps, noise, names, lin=lin,
            hinge=not equality, hard=True, equality=equality, **extra
        )  # fmt: skip
