"""The real-time iteration, as acados' advanced-step RTI: the preparation phase (every
iteration but the last at the predicted x_0, then the linearisation and the elimination down to
x_0) and the feedback phase (the measured x_0's prior added, one small solve), over the
optimiser's loop and kernel plumbing (service/optimizer.py); the prepared point, and the x_0
prior's rows that the feedback phase adds."""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from service.graph import CompiledProblem
from service.step_rules import Damping

if TYPE_CHECKING:
    from service.optimizer import Optimizer


class Prepared:
    """A prepared iteration: its point, its cost without the x_0 prior and its defect, the
    elimination of every variable but x_0's (gtsam: a Bayes net given x_0 and the factor left
    on x_0; chain: the Riccati recursion's gains down to V_0), how many
    iterations the preparation made to reach the point (at the predicted x_0), the
    linearised graph there without the x_0 prior (for a step after a rejected one), and the
    damping to restore if it is discarded."""

    def __init__(
        self, values, point: tuple[float, float], bayes, rest, done: int, linear, damping: int
    ) -> None:
        # point: (cost without the prior, dynamics defect), the merit's parts (service/merit.py)
        self.values, self.point, self.bayes, self.rest = values, point, bayes, rest
        self.done, self.linear = done, linear
        self.damping = damping  # Levenberg-Marquardt's damping exponent before the preparation


class PriorRows:
    """The x_0 prior (the `initial` family) in the kernel's stage arrays, and the orderings that
    eliminate x_0 last."""

    def __init__(self, compiled: CompiledProblem) -> None:
        prog = compiled.program
        self.prog = prog
        self.index = next(i for i, f in enumerate(prog.families) if f.kind == "initial")
        fam = prog.families[self.index]
        self.family = fam
        self.rows = slice(prog.offsets[self.index], prog.offsets[self.index] + fam.rows)
        comps = list(compiled.problem.state)
        self.at = [comps.index(v.component) for v in fam.variables]
        self.keys = [compiled.state_keys[0][v.component] for v in fam.variables]
        self.blocks = [(v, prog._dim(v)) for v in prog.stage_vars if v.offset == 0]
        order = gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(
            compiled.graph, list(compiled.state_keys[0].values())
        )
        keys = [order.at(i) for i in range(order.size())]
        n = len(compiled.state_keys[0])
        self.head, self.tail = gtsam.Ordering(), gtsam.Ordering()
        for k in keys[:-n]:
            self.head.push_back(k)
        for k in keys[-n:]:
            self.tail.push_back(k)
        self.unit = gtsam.noiseModel.Unit.Create(fam.rows)
        dims = [compiled.manifolds[c].dim for c in comps]
        self.nx = sum(dims)
        self.offsets = np.concatenate([[0], np.cumsum(dims)]).astype(int).tolist()
        # the prior's rows are its components' in turn (service/compiler/priors.py)
        self.split, at = [], 0
        for j, key in zip(self.at, self.keys, strict=True):
            d = dims[j]
            self.split.append((j, key, slice(at, at + d)))
            at += d

    def zero(self) -> None:
        """Take the prior's rows at step 0 out of the kernel's arrays (before a linearize)."""
        prog = self.prog
        prog.residual[self.rows, 0] = 0.0
        for v, d in self.blocks:
            prog.jacobian[v][self.rows, 0:d] = 0.0

    def whitened(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The prior at the kernel's x_0 columns and its target now in the parameters, from the
        prior's own kernel (Program.prior_kernel, bound to those buffers): whitened rows r,
        their Jacobian J over the whole x_0 tangent (components in state order), the cost
        0.5‖r‖²."""
        k = self.prog.prior_kernel
        k()
        r = k.outputs[0][:, 0].copy()
        return r, k.outputs[1].copy(), 0.5 * float(r @ r)

    def factors(self, r: np.ndarray, J: np.ndarray) -> list[gtsam.JacobianFactor]:
        """The prior's rows as gtsam factors: one per component where its rows read that
        component alone (the prior's own layout), since gtsam's Python JacobianFactor takes
        at most three keys; one joint factor otherwise."""
        out = []
        for j, key, rows in self.split:
            cols = slice(self.offsets[j], self.offsets[j + 1])
            noise = gtsam.noiseModel.Unit.Create(rows.stop - rows.start)
            out.append(gtsam.JacobianFactor(key, J[rows, cols], -r[rows], noise))
        return out


class RealTimeIteration:
    """One optimiser's prepared tick: `prepare` before the state arrives, `feedback` (the first
    step of the solve that follows), `discard` to drop it. Each is given the optimiser (no
    reference kept: no cycle keeps a swapped-out problem's kernels loaded)."""

    def __init__(self) -> None:
        self.prepared: Prepared | None = None
        self._prior: PriorRows | None = None

    def prepare(self, o: Optimizer, initial: gtsam.Values, columns: tuple) -> bool:
        """The preparation phase, before the state arrives. Every iteration but the last is
        made at the predicted x_0 (acados' advanced-step RTI: realtime mode's first n - 1,
        converge mode's until converged); then every factor is evaluated and linearised at
        that point (the shifted warm start itself when n = 1) with the x_0 prior's rows left
        out, and every variable but x_0's eliminated, so that the feedback phase (the measured
        x_0 as the prior's target) costs one small elimination and a back-substitution. False
        where it does not apply (an x_0 prior over more than 3 components; a point that is not
        finite). Levenberg-Marquardt eliminates the system damped as its next step would be."""
        self.discard(o)
        if self._prior is None:
            self._prior = PriorRows(o.compiled)
        prior = self._prior
        damping = self._exponent(o)  # Levenberg-Marquardt's, as a plain solve starts from it
        if self._prepare(o, initial, columns, prior, damping):
            return True
        self._set_exponent(o, damping)
        return False

    def discard(self, o: Optimizer) -> None:
        """Drop the prepared point, the damping its iterations moved restored, so that the
        solve that follows is the plain one."""
        if self.prepared is not None:
            self._set_exponent(o, self.prepared.damping)
        self.prepared = None

    def _exponent(self, o: Optimizer) -> int:
        return o.rule.exponent if isinstance(o.rule, Damping) else 0

    def _set_exponent(self, o: Optimizer, exponent: int) -> None:
        if isinstance(o.rule, Damping):
            o.rule.exponent = exponent

    def _prepare(
        self, o: Optimizer, initial: gtsam.Values, columns: tuple, prior: PriorRows, damping: int
    ) -> bool:
        """prepare()'s work: the iterations ahead, the linearisation, the partial elimination."""
        o.begin(columns)
        o.merit.reset()
        cfg = o.cfg
        ahead = cfg.iterations - 1 if o.realtime else cfg.max_iterations - 1
        done, values = 0, initial
        if ahead > 0:
            # no constraint extras: in realtime mode the multipliers stay as the tick's base
            # iterations keep them (converge mode updates them at every iteration, as always)
            run = o._iterate(initial, time.perf_counter(), ahead, False)
            values, done, error = run.values, run.iterations, run.error
            if run.status not in ("ok", "converged", "max_iterations"):
                return False
            if o.holds is not values:  # a later trial was worse: the kernel holds it
                error = o.cost(values)
        else:
            error = o.cost(values)
        if not math.isfinite(error):  # the plain solve reports it (diverged)
            return False
        prior_error = 0.5 * float(np.sum(np.square(o.compiled.program.residual[prior.rows, 0])))
        cost, defect = o.merit.at
        prior.zero()  # the linearisation without the prior; feedback adds it at the new target
        linear = o._linearize(values, prior=False)
        rest = None
        if o.riccati is not None:
            # the recursion down to V_0 without the prior: the feedback adds it at the new x_0
            bayes = [g.copy() for g in o.riccati.backward(o.rule.damping)]
        else:
            system = linear
            if isinstance(o.rule, Damping):
                system = o.rule.damped(o, linear, o.rule.exponent)
            try:
                bayes, rest = system.eliminatePartialSequential(prior.head)
            except RuntimeError:  # nearly singular: the plain solve's damped fallback handles it
                o.compiled.forget()  # its rows lack the prior: not a point to report from
                return False
        point = (cost - prior_error, defect)
        self.prepared = Prepared(values, point, bayes, rest, done, linear, damping)
        return True

    def feedback(self, o: Optimizer) -> tuple[float, gtsam.VectorValues, gtsam.GaussianFactorGraph]:
        """The prepared point's cost and first step under the x_0 target now in the kernel's
        parameters (the prior's rows from its own kernel at the prepared x_0), and the
        whole linearised graph there (prior included) for any later step from that point."""
        prep, prior = self.prepared, self._prior
        assert prep is not None and prior is not None
        self.prepared = None
        t = time.perf_counter()
        r, J, error = prior.whitened()
        o.timings["kernel"] += time.perf_counter() - t
        t = time.perf_counter()
        if o.riccati is not None:
            # the whole linearised system gets the prior's rows (a later step from this point
            # solves it again); this step uses the prepared gains, which left them out
            o.riccati.set_prior(prior.rows, r, J)
            try:
                delta = o.riccati.forward(prep.bayes, o.rule.damping, (J, r))
            except RuntimeError:  # a singular stage: the damped step from the whole system
                delta = o.riccati.solve(1e-3)
        else:
            factors = prior.factors(r, J)
            root = gtsam.GaussianFactorGraph()
            root.push_back(prep.rest)
            for factor in factors:
                root.add(factor)
            delta = prep.bayes.optimize(root.eliminateSequential(prior.tail).optimize())
            for factor in factors:
                prep.linear.add(factor)
        o.timings["elimination"] += time.perf_counter() - t
        o.merit.at = (prep.point[0] + error, prep.point[1])
        return o.merit.of(o.merit.at), delta, prep.linear
