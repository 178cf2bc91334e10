"""The pieces of a prepared tick (real-time iteration, as acados' RTI): the prepared point
and its elimination down to x_0, and the x_0 prior's rows that the feedback phase adds."""

from __future__ import annotations

import gtsam
import numpy as np

from service.graph import CompiledProblem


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
