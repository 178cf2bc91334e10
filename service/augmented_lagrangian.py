"""The augmented Lagrangian of the `hard: true` factors: a multiplier λ and a penalty ρ per row
and step, kept across ticks.

A hard row's kernel residual (service/compiler/family_base.py) is, before the noise model's
whitening 1/σ, s · max(g + μ, 0) for g <= 0 and s · (g + μ) for g = 0, with μ = λ/ρ and
s = σ sqrt(ρ). Its square in the cost is ρ/2 · max(g + λ/ρ, 0)², the augmented Lagrangian term
with its constant -λ²/2ρ dropped. The factor's σ cancels: ρ starts at ρ_0 = 1/κ² for every
hard row (`initial_penalty`, κ the `window`), so what a hard factor does is independent of its
sigma (issue 27: at ρ_0 = 1/σ², sigma 1e-3 and 1 gave different plans, and both diverged on the
pendulum). Everything here works on the kernel's own arrays, vectorised per family (no Python
per row):

* measure: the row's violation at the point the kernel was evaluated at, in the constraint's
  units: raw = (whitened row) · σ / s = max(g + μ, 0) gives g = raw - μ where the row is active,
  and g <= -μ <= 0 where it is not; violation max(g, 0), or |g| for an equality;
* update (between Gauss-Newton iterations): λ ← max(0, λ + ρ g) = ρ · raw (equalities
  λ ← λ + ρ g, again ρ · raw) where the row's violation is within the window κ; beyond it λ is
  kept. ρ · violation estimates the multiplier only near the subproblem's solution: a row a
  step crossed unseen (inactive at the linearisation, beyond the lookahead) or a plan far from
  converged reads ρ times an arbitrary distance (1e8 against a true 250 on the cart-pole), and
  such a λ drove every later step off the model. Then ρ grows by `penalty_growth` where the
  violation is above the tolerance and did not shrink to `penalty_shrink` of the last update's,
  capped at `max_penalty_ratio` · ρ_0 (a row beyond the window while the plan is off the
  model: at most once a tick, between shift()s); an inactive row's ρ relaxes towards ρ_0 (by
  `penalty_growth` over DECAY_UPDATES updates), so a row at its boundary keeps its penalty;
* shift: with the warm start, step k's λ and ρ move to step k - s; the new tail repeats the last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.messages import ConstraintReport
from schemas.problem import Solver as SolverSettings
from service.compiler.program import Program

DECAY_UPDATES = 8


def window(cfg: SolverSettings) -> float:
    """κ, in the constraint's own units: a row violated by more than this is far from the
    solution of its subproblem (a step crossed it unseen, or the plan is far from converged),
    so ρ·violation there is no estimate of its multiplier."""
    return max(cfg.constraint_lookahead, 10.0 * cfg.constraint_tolerance)


def initial_penalty(cfg: SolverSettings) -> float:
    """ρ_0 = 1/κ²: a row violated by the window κ costs what a one-sigma error of a soft
    factor does. The same for every hard factor, whatever its sigma."""
    return 1.0 / window(cfg) ** 2


@dataclass
class _Rows:
    """One hard family's rows: where they sit in the kernel's stage arrays and their state."""

    kind: str
    rows: slice  # its rows in the stage layout
    steps: slice  # its steps, the stage arrays' columns
    first: int  # its first step
    equality: bool
    sigma: np.ndarray  # rows x 1
    mu: np.ndarray  # view: the kernel parameters μ (rows x steps)
    scale: np.ndarray  # view: the kernel parameters s (rows x steps)
    names: list[tuple[str, slice]]
    lam: np.ndarray  # λ, rows x steps
    s: np.ndarray  # s = sqrt(ρ σ²), σ the whitening's (the kernel divides by σ)
    s0: np.ndarray  # rows x 1: s at the initial penalty ρ_0
    last: np.ndarray  # the violation at the last update
    violation: np.ndarray  # at the last measure
    grown: np.ndarray  # its ρ grew since the last shift (or reset): at most once a tick
    raw: np.ndarray  # the row / s at the last measure (max(g + μ, 0), or g + μ)
    mu_of: np.ndarray  # μ as write() last put it into `mu` (the kernel's parameters)


class Multipliers:
    """λ and ρ of every hard row of a Program, and the kernel parameters they set."""

    def __init__(self, program: Program, cfg: SolverSettings):
        self.cfg = cfg
        self.tolerance = cfg.constraint_tolerance
        self.window = window(cfg)
        self._growth = math.sqrt(cfg.penalty_growth)  # on s: ρ grows by its square
        self._cap = math.sqrt(cfg.max_penalty_ratio)
        # an inactive row's ρ falls by penalty_growth over DECAY_UPDATES updates: so a row that
        # switches on and off at the boundary keeps its penalty, one long inactive relaxes
        self._decay = cfg.penalty_growth ** (-0.5 / DECAY_UPDATES)
        self.families: list[_Rows] = []
        # the rows held exactly (the dynamics) in the stage arrays, None: the model is weighed
        self._exact: tuple[slice, slice] | None = None
        for i, fam in enumerate(program.families):
            if fam.exact:
                at = program.offsets[i]
                self._exact = (slice(at, at + fam.rows), slice(fam.steps.start, fam.steps.stop))
        hard = [(i, fam) for i, fam in enumerate(program.families) if fam.hard]
        # Every family's state lives in one flat array per quantity, each family's a view of
        # its segment: the update's elementwise algebra runs once over all of them (numpy's
        # per-call cost on these small arrays was the update: 131 us for a rover's two
        # families, a third of a fleet worker's time), the per-family code reads the views.
        total = sum(fam.rows * len(fam.steps) for _, fam in hard)
        flat = {k: np.zeros(total) for k in ("lam", "s", "last", "violation", "raw", "mu")}
        flat["grown"] = np.zeros(total, dtype=bool)
        self._sigma2, self._s0 = np.zeros(total), np.zeros(total)  # σ², s0 per element
        self._inequality = np.zeros(total, dtype=bool)
        at = 0
        for i, fam in hard:
            buf = program.params[i]
            assert buf is not None  # a hard family has at least its μ and s
            n = fam.rows
            shape = (n, len(fam.steps))
            seg = slice(at, at + n * len(fam.steps))
            at = seg.stop
            view = {k: a[seg].reshape(shape) for k, a in flat.items()}
            sigma = 1.0 / np.diag(np.asarray(fam.whiten, dtype=float))
            s0 = sigma[:, None] * math.sqrt(initial_penalty(cfg))
            self._sigma2[seg] = np.broadcast_to(sigma[:, None] ** 2, shape).ravel()
            self._s0[seg] = np.broadcast_to(s0, shape).ravel()
            self._inequality[seg] = not fam.equality
            self.families.append(
                _Rows(
                    kind=fam.kind,
                    rows=slice(program.offsets[i], program.offsets[i] + n),
                    steps=slice(fam.steps.start, fam.steps.stop),
                    first=fam.steps.start,
                    equality=fam.equality,
                    sigma=sigma[:, None],
                    mu=buf[fam.layout["al.mu"]],
                    scale=buf[fam.layout["al.scale"]],
                    names=list(fam.names),
                    lam=view["lam"],
                    s=view["s"],
                    s0=s0,
                    last=view["last"],
                    violation=view["violation"],
                    grown=view["grown"],
                    raw=view["raw"],
                    mu_of=view["mu"],
                )
            )
        self._flat = flat
        # per family, per name template: the step names and their all-zero reports, made once
        self._idle = []
        for f in self.families:
            names = [
                [t.format(k=k) for k in range(f.steps.start, f.steps.stop)] for t, _ in f.names
            ]
            zeros = [
                [ConstraintReport(name=n, kind=f.kind, violation=0.0, multiplier=0.0) for n in ns]
                for ns in names
            ]
            self._idle.append((names, zeros))
        self.reset()

    def __bool__(self) -> bool:
        return bool(self.families)

    # ------------------------------------------------------------------------ tick to tick
    def reset(self) -> None:
        """λ = 0, ρ = ρ_0: a cold start."""
        for f in self.families:
            f.lam[...] = 0.0
            f.s[...] = f.s0
            f.last[...] = np.inf
            f.violation[...] = 0.0
        self._new_tick()
        self.write()

    def reset_rows(self, kind: str, rows: list[int]) -> None:
        """λ = 0, ρ = ρ_0 for the given rows (at every step) of the families of `kind`: a row
        that now stands for another constraint (a neighbour slot given to another vehicle,
        service/fleet) starts cold, the others keep theirs."""
        for f in self.families:
            if f.kind != kind:
                continue
            f.lam[rows] = 0.0
            f.s[rows] = f.s0[rows]
            f.last[rows] = np.inf
            f.violation[rows] = 0.0
        self.write()

    def save(self) -> list[tuple[np.ndarray, ...]]:
        """Copies of every row's λ, ρ and last violation (restore() puts them back)."""
        return [(f.lam.copy(), f.s.copy(), f.last.copy()) for f in self.families]

    def restore(self, saved: list[tuple[np.ndarray, ...]]) -> None:
        for f, (lam, s, last) in zip(self.families, saved, strict=True):
            f.lam[...], f.s[...], f.last[...] = lam, s, last
        self.write()

    def shift(self, s: int) -> None:
        """Move every row's λ and ρ on by s steps with the warm start (the tail repeats the
        horizon's last step), and write them into the kernel's parameters."""
        if s > 0:
            for f in self.families:
                for a in (f.lam, f.s, f.last):
                    n = a.shape[1]
                    if s >= n:
                        a[...] = a[:, -1:]
                    else:
                        a[:, : n - s] = a[:, s:].copy()
                        a[:, n - s :] = a[:, n - s - 1 : n - s]
        self._new_tick()
        self.write()

    def _new_tick(self) -> None:
        for f in self.families:
            f.grown[...] = False

    def write(self) -> None:
        """μ = λ/ρ = λ σ² / s² and s into the kernel's parameter buffers."""
        if not self.families:
            return
        F = self._flat
        np.divide(F["lam"] * self._sigma2, np.square(F["s"]), out=F["mu"])
        for f in self.families:
            f.scale[...] = f.s
            f.mu[...] = f.mu_of

    # ---------------------------------------------------------------- between iterations
    def measure(self, residual: np.ndarray) -> float:
        """Each row's violation at the point the kernel's `residual` (whitened stage rows) was
        evaluated at, with the μ and s now in its parameters; returns the largest."""
        if not self.families:
            return 0.0
        for f in self.families:
            np.multiply(residual[f.rows, f.steps], f.sigma, out=f.raw)
            np.divide(f.raw, f.scale, out=f.raw)
        F = self._flat
        raw = F["raw"]
        g = raw - F["mu"]
        v = np.where(self._inequality, np.where(raw > 0.0, np.maximum(g, 0.0), 0.0), np.abs(g))
        v[~np.isfinite(v)] = np.inf
        F["violation"][...] = v
        return float(np.max(v)) if v.size else 0.0

    def update(self, residual: np.ndarray) -> float:
        """The multiplier and penalty update at the kernel's current point (see the module
        docstring); writes the new μ and s. Returns the largest violation before the update."""
        top = self.measure(residual)
        if not self.families:
            return top
        cfg = self.cfg
        settled = self._on_model(residual)
        F = self._flat
        raw, s, s0, v = F["raw"], F["s"], self._s0, F["violation"]
        rho = np.square(s) / self._sigma2
        lam = rho * raw  # = max(0, λ + ρ g), or λ + ρ g for an equality
        ok = np.isfinite(lam)
        # the first-order estimate only where it is one: a row beyond the window keeps its λ
        keep = v > self.window
        F["lam"][...] = np.where(ok, np.where(keep, F["lam"], lam), 0.0)
        grow = (v > self.tolerance) & (v > cfg.penalty_shrink * F["last"])
        # beyond the window and off the model, at most once a tick: a plan far from converged
        # (a cold swing-up: 21 iterations, a violation that jumps about) would otherwise take ρ
        # to its cap within one tick, and the next steps off the model. On the model, a row
        # held beyond the window by ρ alone (λ kept) needs ρ to grow until it is within it,
        # iteration by iteration in converge mode.
        if not settled:
            grow &= ~(keep & F["grown"])
            F["grown"] |= grow & keep
        s[...] = np.where(grow, np.minimum(s * self._growth, self._cap * s0), s)
        # an inequality's inactive row (λ = 0): its penalty relaxes slowly back towards ρ_0
        relax = self._inequality & (raw <= 0.0)
        s[...] = np.where(relax, np.maximum(s * self._decay, s0), s)
        s[~ok] = s0[~ok]
        F["last"][...] = v
        self.write()
        return top

    def _on_model(self, residual: np.ndarray) -> bool:
        """The plan at the kernel's point follows the model held exactly (its largest defect
        within dynamics_tolerance; True where no model is held exactly)."""
        if self._exact is None:
            return True
        rows, steps = self._exact
        d = np.abs(residual[rows, steps])
        return bool(np.all(d <= self.cfg.dynamics_tolerance))

    # ------------------------------------------------------------------------- reporting
    def report(self) -> list[ConstraintReport]:
        """Per named hard constraint (as in Solution.residuals: vcbf[ball][7]), its largest
        violation at the last measure and its largest |λ| (from the last update)."""
        out = []
        for f, idle in zip(self.families, self._idle, strict=True):
            for (_, sl), names, zeros in zip(f.names, *idle, strict=True):
                viol = np.max(f.violation[sl], axis=0)
                lam = np.max(np.abs(f.lam[sl]), axis=0)
                busy = set(np.flatnonzero((viol != 0.0) | (lam != 0.0)).tolist())
                for j, name in enumerate(names):
                    if j not in busy:  # most rows: satisfied, inactive; one shared report each
                        out.append(zeros[j])
                        continue
                    v, m = float(viol[j]), float(lam[j])
                    out.append(
                        ConstraintReport.model_construct(
                            name=name,
                            kind=f.kind,
                            violation=v if math.isfinite(v) else 1e300,
                            multiplier=m if math.isfinite(m) else 0.0,
                        )
                    )
        return out

    def worst(self, limit: int = 5) -> list[tuple[str, float]]:
        """The rows beyond the tolerance at the last measure, worst first, by name."""
        over: list[tuple[float, str]] = []
        for f in self.families:
            for template, sl in f.names:
                viol = np.max(f.violation[sl], axis=0)
                for j in np.nonzero(viol > self.tolerance)[0]:
                    over.append((float(viol[j]), template.format(k=f.steps.start + int(j))))
        over.sort(key=lambda e: -e[0])
        return [(n, v) for v, n in over[:limit]]

    def whitened_violation(self, w2: np.ndarray) -> None:
        """Replace, in `w2` (squared whitened stage rows), every hard row by its squared
        whitened violation (violation / σ)², so that Solution.residuals reads zero where a hard
        constraint holds, as a soft hinge's does, whatever its multiplier."""
        for f in self.families:
            w2[f.rows, f.steps] = np.square(f.violation / f.sigma)
