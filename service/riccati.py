"""The `chain` linear solver at run time: the Riccati recursion's generated kernels
(service/compiler/chain.py) fed from the stage arrays the factor kernel just wrote.

`linearize()` takes the kernel's rows and Jacobian blocks at its point (in place, or a copy
where a Levenberg-Marquardt retry solves it again after a rejected trial moved the kernel),
`backward(λ)` eliminates every stage down to V_0, `forward(prior)` solves δx_0 and rolls the
feedback laws out into the retraction kernel's tangent inputs (a HeldStep). A prepared tick
zeroes the x_0 prior's rows before `linearize` and gives them to `forward` at the measured x_0."""

from __future__ import annotations

import math

import numpy as np

from service.graph import CompiledProblem, HeldStep


class Riccati:
    """`retries`: a step may be solved again from a linearisation after the kernel moved on
    (Levenberg-Marquardt's rejected trials): the recursion keeps its own copy of the stage
    arrays. Without, it reads the factor kernel's outputs in place (Gauss-Newton linearises
    only where the kernel holds the accepted point)."""

    def __init__(self, compiled: CompiledProblem, retries: bool):
        prog = compiled.program
        self.prog = prog
        self.back, self.fwd = prog.chain
        self._vars = list(prog.stage_vars)
        self._copies = retries
        # the backward pass's inputs (service/compiler/chain.py): R, one J per stage variable,
        # then U, the damping, the prior's switch and the control rate's weights
        n = 1 + len(self._vars)
        self._u, self._damping, self._prior, rate = n, n + 1, n + 2, n + 3
        self.back.bind(inputs={rate: prog.rate_weights})
        if not retries:
            arrays = [prog.residual, *(prog.jacobian[v] for v in self._vars)]
            bound = dict(enumerate(arrays))
            bound[self._u] = prog.controls
            self.back.bind(inputs=bound)
        nx = sum(m.dim for m in compiled.manifolds.values())
        self._dims = [m.dim for m in compiled.manifolds.values()]
        fam = next(f for f in prog.families if f.kind == "initial")
        self._no_prior = (np.zeros((fam.rows, nx)), np.zeros(fam.rows))
        self.gains: list[np.ndarray] | None = None  # the last backward pass's outputs
        # the forward pass reads the backward pass's outputs where it wrote them: (P0, q0) and
        # (K, k, A, B, a) are its inputs 0-1 and 5-9 (copying them in was ~4 us a step)
        gains = dict(zip((0, 1, 5, 6, 7, 8, 9), self.back.outputs, strict=True))
        self.fwd.bind(inputs=gains)

    def linearize(self, prior: bool = True) -> None:
        """The linear system at the kernel's point (its rows and Jacobian blocks now); `prior`
        False: without the x_0 prior's rows (a prepared tick's)."""
        b, prog = self.back, self.prog
        b.inputs[self._prior][...] = 1.0 if prior else 0.0
        if not self._copies:
            return
        np.copyto(b.inputs[0], prog.residual)
        for j, v in enumerate(self._vars, start=1):
            np.copyto(b.inputs[j], prog.jacobian[v])
        np.copyto(b.inputs[self._u], prog.controls)

    def set_prior(self, rows: slice, r: np.ndarray, J: np.ndarray) -> None:
        """The x_0 prior's whitened rows at step 0 of the linearised system (after a prepared
        tick's feedback), so a later step from the same point solves the whole system."""
        b = self.back
        b.inputs[self._prior][...] = 1.0
        b.inputs[0][rows, 0] = r
        at = 0
        for j, v in enumerate(self._vars, start=1):
            if v.offset == 0 and v.component is not None:
                d = self.prog._dim(v)
                b.inputs[j][rows, 0:d] = J[:, at : at + d]
                at += d

    def backward(self, damping: float) -> list[np.ndarray]:
        self.back.inputs[self._damping][...] = damping
        self.back()
        self.gains = self.back.outputs
        return self.gains

    def forward(
        self,
        gains: list[np.ndarray],
        damping: float,
        prior: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> HeldStep:
        """The step from `gains` (a backward pass's outputs), `prior`: the x_0 prior's whitened
        (J, r) left out of them; it stays in the forward kernel's outputs, which the retraction
        kernel reads (the next forward pass overwrites it). RuntimeError if not finite."""
        f = self.fwd
        J, r = prior if prior is not None else self._no_prior
        if gains is not self.back.outputs:  # a prepared tick's saved gains
            for dst, src in zip(self.back.outputs, gains, strict=True):
                dst[...] = src
        f.inputs[2][...] = J
        f.inputs[3][:, 0] = r
        f.inputs[4][...] = damping
        f()
        DX, DU = f.outputs
        # a NaN or inf anywhere makes the sum one (a finite step past 1e308 in sum is no step)
        if not math.isfinite(DX.sum() + DU.sum()):
            raise RuntimeError("the Riccati recursion met a singular stage")
        return HeldStep(DX, DU, self._dims)

    def solve(self, damping: float = 0.0) -> HeldStep:
        return self.forward(self.backward(damping), damping)
