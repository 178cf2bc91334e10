"""A solve's Solution from the kernel's buffers: every named residual, the plan in wire form,
the reference window and obstacle predictions it was solved against, the status it earned.

Everything a tick can know before it solves (which rows land on which name, the control
rate's weights, the hard control box) is planned once here at construction; per tick the
report is a few vectorised passes over the kernel's input and output arrays."""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np

from schemas.messages import OK_STATUSES, Detail, ObstaclePrediction, Solution, construct
from schemas.problem import ControlRateFactor
from service import violations
from service.augmented_lagrangian import Multipliers
from service.graph import CompiledProblem


class Reporter:
    """The report plan of one compiled problem (`Solver` holds one)."""

    def __init__(self, compiled: CompiledProblem, multipliers: Multipliers) -> None:
        self.compiled = compiled
        self.problem = problem = compiled.problem
        self.program = program = compiled.program
        self.manifolds = compiled.manifolds
        self.multipliers = multipliers
        self.names = list(compiled.grouped())
        slot = {n: i for i, n in enumerate(self.names)}
        # every compiled row of every named group at every step it acts on: its entry of the
        # squared stage rows (C order) and its name's slot, summed per name in one bincount
        width = program.N + 1
        index, gather = [], []
        for i, fam in enumerate(program.families):
            offset = program.offsets[i]
            for template, rows in fam.names:
                for k in fam.steps:
                    name = slot[template.format(k=k)]
                    for row in range(offset + rows.start, offset + rows.stop):
                        gather.append(row * width + k)
                        index.append(name)
        self._index = np.array(index, dtype=np.intp)
        self._gather = np.array(gather, dtype=np.intp)
        self._w2 = np.zeros((program.stage_rows, width))  # squared stage rows, C order
        # the C++ factors (control rate, constant weights): their squared whitened errors from
        # the kernel's controls in numpy, not one wrapper call per factor
        native = [slot[f.name] for f in compiled.catalogue if f.family is None]
        self._native: slice | list[int] = native
        if native and native == list(range(native[0], native[0] + len(native))):
            self._native = slice(native[0], native[0] + len(native))
        rate: ControlRateFactor | None = problem.factor("control_rate")
        self._rate: tuple[np.ndarray | None, float] | None = None
        if native:
            assert rate is not None and len(native) == problem.horizon.steps - 1
            # as gtsam's noise models compute it (to Eigen's summation order: the last bit or
            # one ulp): a Diagonal (sigmas that differ) whitens, then squares; an Isotropic
            # (one sigma, or all equal: Diagonal.Sigmas makes those isotropic) squares, then
            # scales by 1/σ twice
            sigma = np.broadcast_to(np.asarray(rate.sigma, dtype=float), (problem.control_dim,))
            if sigma.size == 0 or np.all(sigma == sigma[0]):
                self._rate = (None, 1.0 / float(sigma[0]) if sigma.size else 1.0)
            else:
                self._rate = ((1.0 / sigma)[:, None], 1.0)
        self.hinges = violations.HingePlan(program)
        self.box = None  # hard control bounds: (lo, hi) as m x 1 columns
        bounds = problem.factor("control_bounds")
        if bounds is not None and bounds.hard:
            lo, hi = problem.control_box()
            self.box = (np.array(lo, float)[:, None], np.array(hi, float)[:, None])
        self.margins = problem.obstacle_margins()  # per obstacle, the largest a CBF keeps
        self._components = list(problem.state)
        self._control_slices = list(program.model.control_slices.items())
        # the dynamics rows and what takes them back to tangent units (soft: their whitening's
        # inverse; held exactly they are the defect itself), None without a dynamics factor
        self._dynamics: tuple[slice, np.ndarray | None, bool] | None = None
        for i, fam in enumerate(program.families):
            if fam.kind == "dynamics":
                rows = slice(program.offsets[i], program.offsets[i] + fam.rows)
                unwhiten = None if fam.exact else np.linalg.inv(np.asarray(fam.whiten, float))
                self._dynamics = (rows, unwhiten, fam.exact)

    # ------------------------------------------------------------------------ context
    def wire_context(self, context: tuple[dict, dict]) -> tuple[list, list]:
        """The Solution's reference window and obstacle predictions in wire form, from a solve's
        `context`: (the stacked reference points per component, `window_arrays`; per obstacle
        its predicted positions and track). They do not depend on the solution; only the full
        detail carries them."""
        ref, predicted = context
        targeted = [c for c in self._components if c in ref]
        if targeted:
            wire = [self.manifolds[c].codec.encode_many(ref[c]) for c in targeted]
            reference = [dict(zip(targeted, row, strict=True)) for row in zip(*wire, strict=True)]
        else:  # nothing targeted: an empty point per step
            reference = [{} for _ in range(self.problem.horizon.steps + 1)]
        # the solver's own output is well-formed by construction: skip re-validation
        obstacles = [
            ObstaclePrediction.model_construct(
                name=name,
                shape=track.spec.shape,
                radius=track.radius,
                margin=self.margins.get(name, 0.0),
                positions=pos.tolist(),
            )
            for name, (pos, track) in predicted.items()
        ]
        return reference, obstacles

    # ---------------------------------------------------------------------- residuals
    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """Whitened residual norm per named factor (in `names` order), from the kernel's rows
        at `values`; after this the kernel's buffers hold `values`. A hard row reads the
        violation the multipliers last measured (Solver._finish updates them at the solution
        first); nothing else is written."""
        prog = self.program
        self.compiled.hold(values)
        with np.errstate(over="ignore", invalid="ignore"):  # past float range: named later
            w = np.square(prog.residual, out=self._w2)  # whitened stage rows
            if self.multipliers:
                # a hard row reports its whitened violation, not its shifted AL row
                self.multipliers.whitened_violation(w)
            sq = np.bincount(
                self._index, weights=w.ravel()[self._gather], minlength=len(self.names)
            )
            if self._rate is not None:
                whiten, inv = self._rate
                U = prog.controls
                du = np.subtract(U[:, 1:], U[:, :-1])
                if whiten is not None:
                    du *= whiten
                sq[self._native] += np.einsum("ij,ij->j", du, du) * inv * inv
            return np.sqrt(np.maximum(sq, 0.0))

    # ------------------------------------------------------------------------- defect
    def defect(self) -> tuple[float, int] | None:
        """The plan's largest dynamics defect (inf-norm, tangent units) and its step, at the
        kernel's point; None without a dynamics factor or past float range."""
        if self._dynamics is None:
            return None
        rows, unwhiten, _ = self._dynamics
        raw = self.program.residual[rows, : self.problem.horizon.steps]
        if unwhiten is not None:
            raw = unwhiten @ raw
        if not raw.size:
            return None
        # the first largest |row| in step order; a NaN is the largest to argmax, so one pass
        # finds it or the largest finite row (its column is the step)
        size = np.abs(raw.T)
        i = int(np.argmax(size))
        value = float(size.flat[i])
        if not math.isfinite(value):
            return None
        return value, i // size.shape[1]

    # ------------------------------------------------------------------------- report
    def solution(
        self,
        values,
        status,
        iterations,
        t,
        context,
        start,
        message,
        detail: Detail = "full",
        catalogue_id: str = "",
        reflown: str = "",
    ) -> tuple[Solution, tuple | None]:
        """The Solution of a solve at `values`, at `detail` (SolveRequest.detail: what a lower
        level leaves empty), and the plan's kernel columns and controls, copied (the next
        tick's warm start; None for a plan past float range). Every level judges the status
        alike, and keeps in the Solution what `expand` needs for the full one. `reflown`: the
        note of a plan flown again from its controls (service/flyable.py), "" for none."""
        p = self.problem
        prog = self.program
        norms = self.residuals(values)  # after this the kernel's buffers hold `values`
        if self.box is not None:
            # hard control bounds: the plan's controls are projected onto their box (what its
            # ConstraintReports measured before, and the status judges, is the optimiser's own)
            np.clip(prog.controls, self.box[0], self.box[1], out=prog.controls)
        finite = np.isfinite(prog.controls).all() and all(
            np.isfinite(c).all() for c in prog.columns
        )
        plan = None
        if finite:
            plan = ([c.copy() for c in prog.columns], prog.controls.copy())
        else:
            # the wire carries finite numbers only: a plan past float range is no plan
            status, message = (
                "diverged",
                "the plan left float range (non-finite controls or states)",
            )
        # Σ r² in name order, one addition after another as Python's sum adds floats (cumsum is
        # sequential; np.sum's pairwise order would differ in the last bits)
        total = 0.5 * float(np.cumsum(norms * norms)[-1]) if norms.size else 0.0
        if not np.isfinite(norms).all():
            # the wire carries numbers only: a residual past float range is left out and named
            overflow = [
                n for n, r in zip(self.names, norms.tolist(), strict=True) if not math.isfinite(r)
            ]
            status = "diverged"
            note = f"residuals beyond float range: {', '.join(overflow[:5])}"
            message = f"{message}; {note}" if message else note
        defect = self.defect()
        judged = status in OK_STATUSES  # every check below names its rows, whichever fail
        if judged and defect is not None and self._dynamics[2]:
            # the model held exactly: a plan beyond its tolerance is one the vehicle cannot fly
            tol = p.solver.dynamics_tolerance
            if defect[0] > tol:
                note = f"dynamics[{defect[1]}] defect {defect[0]:.3g} > dynamics_tolerance {tol:g}"
                message = f"{message}; {note}" if message else note
                status = "constraint_violation"
        if judged:
            # a soft constraint bent beyond the tolerance is not ok, whatever the optimiser says
            tolerance = p.solver.violation_tolerance
            top, worst = self.hinges.worst(prog.residual, tolerance)
            if top > tolerance:
                note = violations.describe(worst, tolerance)
                message = f"{message}; {note}" if message else note
                status = "constraint_violation"
            al = self.multipliers
            if al and any(
                float(np.max(f.violation, initial=0.0)) > al.tolerance for f in al.families
            ):
                # a hard factor still beyond its tolerance after the iteration budget
                note = "hard " + violations.describe(al.worst(), al.tolerance)
                message = f"{message}; {note}" if message else note
                status = "constraint_violation"
        if reflown and status != "diverged":
            # the optimiser's plan broke the model or the hard bounds: the one reported is its
            # controls flown again (service/flyable.py), never an ok one
            message = f"{message}; {reflown}" if message else reflown
            status = "constraint_violation"
        # the multipliers move on with the next tick: their report is taken now, at any level
        constraints = self.multipliers.report() if self.multipliers else []
        rest = (self, plan, norms, context, constraints)
        fields = dict(
            status=status,
            t=t,
            controls=self._controls(plan, first_only=detail == "first_control"),
            states=self._states(plan) if detail != "first_control" else [],
            reference=[],
            obstacles=[],
            cost=total if math.isfinite(total) else None,
            iterations=iterations,
            solve_ms=0.0,
            residuals={},
            constraints=[],
            dynamics_defect=None if defect is None else defect[0],
            dynamics_defect_step=None if defect is None else defect[1],
            message=message,
            catalogue_id=catalogue_id,
            detail=detail,
        )
        if detail == "full":
            fields.update(self._full_fields(rest))
        sol = construct(Solution, fields, {"_rest": rest})
        # the solve's time includes building its Solution: set on the field construct() wrote
        sol.__dict__["solve_ms"] = (time.perf_counter() - start) * 1000.0
        return sol, plan

    def _controls(self, plan, first_only: bool) -> list[dict]:
        if plan is None:
            return []
        names = [name for name, _ in self._control_slices]
        if not names:  # no controls: an empty one per step
            return [{}] if first_only else [{} for _ in range(self.problem.horizon.steps)]
        U = plan[1][:, :1] if first_only else plan[1]
        split = [U[sl].T.tolist() for _, sl in self._control_slices]
        return [dict(zip(names, row, strict=True)) for row in zip(*split, strict=True)]

    def _states(self, plan) -> list[dict]:
        if plan is None:
            return []
        comps = self._components
        columns = [
            self.manifolds[c].codec.encode_columns(buf)
            for c, buf in zip(comps, plan[0], strict=True)
        ]
        return [dict(zip(comps, row, strict=True)) for row in zip(*columns, strict=True)]

    def _full_fields(self, rest: tuple) -> dict:
        """The fields only the full detail carries, from what `solution` kept (`rest`)."""
        _, _, norms, context, constraints = rest
        residuals = dict(zip(self.names, norms.tolist(), strict=True))
        if not np.isfinite(norms).all():  # left out, and named in the message
            residuals = {n: r for n, r in residuals.items() if math.isfinite(r)}
        reference, obstacles = self.wire_context(context)
        return dict(
            residuals=residuals, reference=reference, obstacles=obstacles, constraints=constraints
        )

    @staticmethod
    def expand(sol: Solution) -> Solution:
        """`sol` at full detail: itself if it is, else a copy with the plan, the residuals by
        name, the reference and obstacle predictions and the constraints filled in from what
        the solve kept (valid after later solves too). ValueError for a lower-detail Solution
        no solver made (one parsed from the wire keeps nothing to expand from)."""
        if sol.detail == "full":
            return sol
        if sol._rest is None:
            raise ValueError(f"a {sol.detail} Solution that no solver made cannot be expanded")
        reporter, plan = sol._rest[:2]
        fields = {
            **sol.__dict__,
            "controls": reporter._controls(plan, first_only=False),
            "states": reporter._states(plan),
            **reporter._full_fields(sol._rest),
            "detail": "full",
        }
        return construct(type(sol), fields, sol.__pydantic_private__)
