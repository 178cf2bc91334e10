"""The prior and dynamics families: x_0 (P_0 of eq. 8), the reference (eq. 14) and terminal (P of
eq. 4) priors, the control reference and the dynamics (eqs. 10-11): the families whose targets
or times the solver writes each tick."""

from __future__ import annotations

import casadi as ca
import gtsam
import numpy as np

from schemas.problem import DynamicsFactor
from service.compiler.family_base import Family, FamilyBuilder, _sigmas
from service.compiler.params import ParamLayout


class PriorFamilies(FamilyBuilder):
    def priors(self) -> list[Family]:
        """x_0 (P_0 of eq. 8), the reference (eq. 14) and terminal (P of eq. 4) priors and the
        control reference: families whose targets the solver writes each tick."""
        p, N = self.problem, self.N
        out = [
            self.prior("initial", {c: p.solver.initial_sigma for c in p.state}, range(1), "initial")
        ]
        ref, term = p.factor("reference"), p.factor("terminal")
        last = N - 1 if term is not None else N
        if ref is not None and last >= 1:
            out.append(self.prior("reference", ref.sigma, range(1, last + 1), "reference[{k}]"))
        if term is not None:
            out.append(self.prior("terminal", term.sigma, range(N, N + 1), "terminal"))
        cref = p.factor("control_reference")
        if cref is not None:
            out.append(self.control_reference(cref.sigma))
        return out

    def prior(self, kind: str, sigma: dict, steps: range, name: str) -> Family:
        """x_k ⊟ target_k per weighted component (eq. 14, P of eq. 4, P_0 of eq. 8): Log of
        target⁻¹ x, gtsam's prior error; the targets are per-step parameters (their columns)."""
        m = self.model
        cols, u, t = self._step_symbols()
        comps = list(sigma)
        layout = ParamLayout()
        targets = {c: layout.add(f"target.{c}", m.manifolds[c].data) for c in comps}
        pts, ref = m.points(cols[0]), m.points(targets)
        r = ca.vertcat(*[m.manifolds[c].sym_local(ref[c], pts[c]) for c in comps])
        sig = np.concatenate([_sigmas(sigma[c], m.manifolds[c].dim) for c in comps])
        return self._family(
            kind,
            r,
            cols,
            u,
            layout,
            steps,
            gtsam.noiseModel.Diagonal.Sigmas(sig),
            [(name, slice(0, r.shape[0]))],
            param_kind="targets",
            targets=comps,
        )

    def control_reference(self, sigma: float | list[float]) -> Family:
        """u_k - u_k^ref, the targets per-step parameters."""
        cols, u, t = self._step_symbols()
        layout = ParamLayout()
        target = layout.add("u_ref", self.model.m)
        noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(sigma, self.model.m))
        return self._family(
            "control_reference",
            u - target,
            cols,
            u,
            layout,
            range(0, self.N),
            noise,
            [("control_reference[{k}]", slice(0, self.model.m))],
            param_kind="controls",
        )

    def dynamics(self, spec: DynamicsFactor) -> Family:
        cols, u, t = self._step_symbols((0, 1))
        m = self.model
        r = m.residual(m.points(cols[0]), u, m.points(cols[1]), t, self.dt)
        # held exactly, the rows are the defect in tangent units (no weight: a step satisfies
        # them whatever their scale); soft, whitened by the file's noise
        noise = (
            self._dynamics_noise(spec) if spec.soft else gtsam.noiseModel.Unit.Create(r.shape[0])
        )
        steps = range(0, self.N)
        layout = ParamLayout()
        layout.add("t", t)
        return self._family(
            "dynamics",
            r,
            cols,
            u,
            layout,
            steps,
            noise,
            [("dynamics[{k}]", slice(0, r.shape[0]))],
            param_kind="time",
            exact=not spec.soft,
        )

    def _dynamics_noise(self, spec: DynamicsFactor) -> gtsam.noiseModel.Base:
        dims = {c: mm.dim for c, mm in self.model.manifolds.items()}
        offsets, i = {}, 0
        for c, d in dims.items():
            offsets[c] = slice(i, i + d)
            i += d
        if spec.sigma is not None:
            s = np.concatenate([_sigmas(spec.sigma[c], d) for c, d in dims.items()])
            return gtsam.noiseModel.Diagonal.Sigmas(s)
        # eq. (11): rotation rows sigma_w² dt², each position/velocity pair the acceleration
        # noise's [[dt²/4, dt/2], [dt/2, 1]] sigma_a² dt² (singular: `regularization` is added)
        dt, sa2, sw2 = self.dt, spec.sigma_acc**2, spec.sigma_omega**2
        P = np.zeros((i, i))
        for c, sl in offsets.items():
            if self.problem.state[c] in ("SO2", "SO3"):
                P[sl, sl] = sw2 * np.eye(dims[c])
        for c, w in self.model.pairs.items():
            a, b, n = offsets[c], offsets[w], dims[c]
            P[a, a] = 0.25 * dt * dt * sa2 * np.eye(n)
            P[a, b] = P[b, a] = 0.5 * dt * sa2 * np.eye(n)
            P[b, b] = sa2 * np.eye(n)
        P *= dt * dt
        P += spec.regularization * np.diag(np.diag(P))
        if np.any(np.diag(P) <= 0):  # the schema's eq. (11) check lets none through
            raise ValueError("eq. (11) noise leaves a dynamics row without covariance")
        return gtsam.noiseModel.Gaussian.Covariance(P)
