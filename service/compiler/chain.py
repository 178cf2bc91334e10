"""The horizon's Gauss-Newton step as a Riccati recursion, written symbolically and generated
into the problem's kernel library (the `chain` linear solver).

A horizon's factor graph is a chain: stage k's rows read x_k, u_k and x_{k+1}, the control rate
reads u_{k-1} and u_k. Eliminated in time order from the end, with the dynamics rows held as
equalities (δx_{k+1} = A_k δx_k + B_k δu_k + a_k, solved from the linearised model), it is a
block Riccati recursion: each stage leaves a quadratic value function V_k of its interface
s_k = [δx_k; δu_{k-1}] (δu_{k-1} because the rate couples it to δu_k) and a feedback law
δu_k = K_k s_k + κ_k. The backward pass stops at V_0; the forward pass solves δx_0 (with the
x_0 prior's rows given apart, so a prepared tick adds the measured x_0 there alone, acados'
RTI split) and rolls the laws out. Both are CasADi functions over the kernel's own stage arrays
(rows and Jacobian blocks of every step), the stage's sparsity taken from the families'
expressions so that structurally zero blocks cost nothing; `damping` adds λ‖δ‖² to every
variable (Levenberg-Marquardt). gtsam's elimination of the same linearised graph, with the
dynamics as constrained rows, is the general path and the reference (tests hold them to 1e-9).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from service.compiler.families import Var

if TYPE_CHECKING:
    from service.compiler.program import Program


def applies(program: Program) -> str | None:
    """Why the chain recursion cannot take this program's step (None: it can)."""
    exact = [f for f in program.families if f.exact]
    if not exact:
        return "the dynamics are soft (soft: true): the step needs gtsam's elimination"
    if program.model.m == 0:
        return "no controls"
    fam = exact[0]
    if fam.steps != range(0, program.N):
        return "the dynamics do not act on every step"
    return None


EXPANDED_LIMIT = 20000  # SX instructions of a stage beyond which it is built as MX (above)


class _Structure:
    """Per family: which entries of its whitened Jacobian blocks and rows are structurally zero
    or constant (from its expression), so the stage functions skip them."""

    def __init__(self, program: Program):
        self.blocks: list[dict[Var, tuple[np.ndarray, np.ndarray]]] = []
        weights = ca.SX.sym("w", program.stage_rows)
        for k, f in enumerate(program.families):
            ins = [
                ca.SX.sym(f"i{j}", f.fn.size1_in(j), f.fn.size2_in(j)) for j in range(f.fn.n_in())
            ]
            outs = f.fn.call(ins)
            # the kernel's whitening is runtime data where diagonal (Program._whitening): an
            # entry is constant only if it is whatever the weights
            W = program._whitening(k, weights)
            per: dict[Var, tuple[np.ndarray, np.ndarray]] = {}
            for v, J in zip(f.variables, outs[1:], strict=True):
                Jw = ca.mtimes(W, J)
                live = np.zeros(Jw.shape)
                const = np.zeros(Jw.shape)
                for i in range(Jw.shape[0]):
                    for j in range(Jw.shape[1]):
                        e = Jw[i, j]
                        if e.is_constant():
                            const[i, j] = float(e)
                        else:
                            live[i, j] = 1.0
                per[v] = (live, const)
            self.blocks.append(per)


class ChainBuilder:
    def __init__(self, program: Program, prefix: str):
        self.p = program
        self.prefix = prefix
        model = program.model
        self.comps = list(program.problem.state)
        self.dims = [model.manifolds[c].dim for c in self.comps]
        self.nx = int(sum(self.dims))
        self.nu = model.m
        self.n = self.nx + self.nu
        self.R = program.stage_rows
        self.N = program.N
        self.rate = program.rate_sigma is not None  # its weights: the stage's `rate_w` input
        self.structure = _Structure(program)
        i = next(j for j, f in enumerate(program.families) if f.exact)
        self.exact = slice(program.offsets[i], program.offsets[i] + program.families[i].rows)
        self.initial = next(j for j, f in enumerate(program.families) if f.kind == "initial")
        # the stage's algebra as SX, expanded to scalar code (fastest: circle's backward pass
        # 49 us at -O3, against 330 us as MX); beyond EXPANDED_LIMIT instructions as MX, calls
        # to dense and sparse-QR loops instead: an expanded 24-variable chain stage (acados'
        # chain of 5 masses, 41k instructions) is 1.8 MB of C that gcc takes minutes over
        self.S = ca.SX
        self._stage = self.stage()
        if self._stage.n_instructions() > EXPANDED_LIMIT:
            self.S = ca.MX
            self._stage = self.stage()

    # ------------------------------------------------------------------ one stage
    def _stage_blocks(self, steps: range):
        """Symbolic inputs of a step (rows, one block per stage variable, and `on`: 1 per family
        acting there, 0 not) and the matrices they make, with the structure of the families
        acting at any of `steps`: one function serves every step in them."""
        p, S = self.p, self.S
        r_in = S.sym("r", self.R)
        J_in = {v: S.sym(f"J{j}", self.R, p._dim(v)) for j, v in enumerate(p.stage_vars)}
        on = S.sym("on", len(p.families))
        rmask = np.zeros(self.R)
        select = np.zeros((self.R, len(p.families)))  # row i is family j's: its gate is on[j]
        blocks = {
            v: (np.zeros((self.R, p._dim(v))), np.zeros((self.R, p._dim(v)))) for v in p.stage_vars
        }
        for i, f in enumerate(p.families):
            if not any(k in f.steps for k in steps):
                continue
            rows = slice(p.offsets[i], p.offsets[i] + f.rows)
            rmask[rows] = 1.0
            select[rows, i] = 1.0
            for v, (live, const) in self.structure.blocks[i].items():
                blocks[v][0][rows] = live
                blocks[v][1][rows] = const
        # structural zeros made structural (projected out), so the algebra skips them
        gate = ca.mtimes(ca.sparsify(ca.DM(select)), on)
        r = ca.project(r_in, ca.sparsify(ca.DM(rmask)).sparsity()) * gate
        G = ca.diag(gate)
        J = {
            v: ca.mtimes(
                G,
                ca.project(J_in[v], ca.sparsify(ca.DM(live)).sparsity())
                + ca.sparsify(ca.DM(const)),
            )
            for v, (live, const) in blocks.items()
        }
        return r_in, J_in, on, r, J

    def _solve(self, A, B):
        """A⁻¹ B: expanded symbolically (SX), or CasADi's generated sparse QR (MX)."""
        return ca.solve(A, B) if self.S is ca.SX else ca.solve(A, B, "qr")

    def _joint(self, J: dict, offset: int) -> ca.SX | ca.MX:
        """The R x nx block of every component at step k + offset (zeros where unread)."""
        cols, S = [], self.S
        for c, d in zip(self.comps, self.dims, strict=True):
            v = Var(c, offset)
            cols.append(J[v] if v in J else S.zeros(self.R, d))
        return ca.horzcat(*cols)

    def stage(self) -> ca.Function:
        """Any step k < N: (r, J..., on, rate, u_k, u_{k-1}, P', p', λ) -> (P, p, K, κ, A, B,
        a); `rate` 1 where the control rate acts (1 <= k <= N - 1)."""
        nx, nu, n, S = self.nx, self.nu, self.n, self.S
        r_in, J_in, on, r, J = self._stage_blocks(range(0, self.N))
        Jx, Jx1 = self._joint(J, 0), self._joint(J, 1)
        Ju = J[Var(None)] if Var(None) in J else S.zeros(self.R, nu)
        E = self.exact
        soft = np.ones(self.R, dtype=bool)
        soft[E] = False
        W = np.nonzero(soft)[0].tolist()  # the weighed rows
        # the linearised model, solved for δx_{k+1}
        C = Jx1[E, :]
        Aba = -self._solve(C, ca.horzcat(Jx[E, :], Ju[E, :], r[E]))  # one factorisation
        A, B, a = Aba[:, :nx], Aba[:, nx : nx + nu], Aba[:, nx + nu]
        # the other rows with δx_{k+1} substituted: a quadratic in y = [δx_k; δu_{k-1}; δu_k]
        Sx1 = Jx1[W, :]
        Gx = Jx[W, :] + ca.mtimes(Sx1, A)
        Gu = Ju[W, :] + ca.mtimes(Sx1, B)
        g0 = r[W] + ca.mtimes(Sx1, a)
        G = ca.horzcat(Gx, S.zeros(len(W), nu), Gu)
        H = ca.mtimes(G.T, G)
        g = ca.mtimes(G.T, g0)
        u, up, rate = S.sym("u", nu), S.sym("up", nu), S.sym("rate")
        w = S.sym("rate_w", nu)  # 1 / the control rate's sigma: runtime data, as every weight
        if self.rate:
            D = ca.horzcat(S.zeros(nu, nx), -ca.diag(w), ca.diag(w))
            H = H + rate * ca.mtimes(D.T, D)
            g = g + rate * ca.mtimes(D.T, w * (u - up))
        # the value function of [δx_{k+1}; δu_k] = M y + m, damped
        P1, p1, lam = S.sym("P", n, n), S.sym("q", n), S.sym("lam")
        M = ca.vertcat(
            ca.horzcat(A, S.zeros(nx, nu), B),
            ca.horzcat(S.zeros(nu, nx + nu), S.eye(nu)),
        )
        m = ca.vertcat(a, S.zeros(nu))
        Pd = P1 + lam * S.eye(n)
        H = H + ca.mtimes([M.T, Pd, M])
        g = g + ca.mtimes(M.T, ca.mtimes(Pd, m) + p1)
        Hss, Hsu, Huu = H[:n, :n], H[:n, n:], H[n:, n:]
        Kk = -self._solve(Huu, ca.horzcat(Hsu.T, g[n:]))
        K, kap = Kk[:, :n], Kk[:, n]
        P = Hss + ca.mtimes(Hsu, K)
        P = 0.5 * (P + P.T)
        q = g[:n] + ca.mtimes(Hsu, kap)
        ins = [r_in, *J_in.values(), on, rate, u, up, P1, p1, lam, w]
        outs = [P, q, K, kap, A, B, a]
        name = f"{self.prefix}_chain_stage"
        opts = {"cse": True} if S is ca.SX else {}
        return ca.Function(name, ins, [ca.densify(o) for o in outs], opts)

    def terminal(self) -> ca.Function:
        """Step N: (r, J...) -> (P, p) of [δx_N; δu_{N-1}]."""
        N, nu, S = self.N, self.nu, self.S
        r_in, J_in, _, r, J = self._stage_blocks(range(N, N + 1))
        r = ca.substitute(r, _, S(ca.DM.ones(_.shape[0])))
        Jx = ca.substitute(self._joint(J, 0), _, S(ca.DM.ones(_.shape[0])))
        G = ca.horzcat(Jx, S.zeros(self.R, nu))
        P = ca.mtimes(G.T, G)
        q = ca.mtimes(G.T, r)
        return ca.Function(
            f"{self.prefix}_chain_t", [r_in, *J_in.values()], [ca.densify(P), ca.densify(q)]
        )

    # ------------------------------------------------------------------ the passes
    def functions(self) -> list[ca.Function]:
        """The backward pass over the kernel's stage arrays (the x_0 prior's rows in them, or
        zeroed there by a prepared tick) and the forward pass (the prior's rows given apart)."""
        p, N, nx, nu, n = self.p, self.N, self.nx, self.nu, self.n
        stage, terminal = self._stage, self.terminal()
        Rm = ca.MX.sym("R", self.R, N + 1)
        Jm = {
            v: ca.MX.sym(f"J{j}", self.R, p._dim(v) * (N + 1)) for j, v in enumerate(p.stage_vars)
        }
        U = ca.MX.sym("U", nu, N)
        lam = ca.MX.sym("lam")
        prior = ca.MX.sym("prior")  # 1: the x_0 prior's rows are in R and J; 0: left out
        rate_w = ca.MX.sym("rate_w", nu)  # Program.rate_weights

        def blocks(k: int) -> list:
            return [Jm[v][:, k * p._dim(v) : (k + 1) * p._dim(v)] for v in p.stage_vars]

        P, q = terminal(Rm[:, N], *blocks(N))
        Ks, ks, As, Bs, as_ = [], [], [], [], []
        for k in range(N - 1, -1, -1):
            on = [ca.MX(1.0 if k in f.steps else 0.0) for f in p.families]
            if k == 0:  # a constant Jacobian entry of the prior is in the stage, not in J
                on[self.initial] = prior
            rate = 1.0 if 1 <= k <= N - 1 else 0.0
            up = U[:, k - 1] if k >= 1 else ca.MX.zeros(nu)
            P, q, K, kap, A, B, a = stage(
                Rm[:, k], *blocks(k), ca.vertcat(*on), rate, U[:, k], up, P, q, lam, rate_w
            )
            Ks.insert(0, K)
            ks.insert(0, kap)
            As.insert(0, A)
            Bs.insert(0, B)
            as_.insert(0, a)
        outs = [P[:nx, :nx], q[:nx], ca.horzcat(*Ks), ca.horzcat(*ks)]
        outs += [ca.horzcat(*As), ca.horzcat(*Bs), ca.horzcat(*as_)]
        ins = [Rm, *Jm.values(), U, lam, prior, rate_w]  # the order Riccati's indices name
        out = [ca.Function(f"{self.prefix}_chain_back", ins, outs)]
        # forward: δx_0 from V_0 (plus the prior's rows given apart), then the laws rolled out
        # δx_0 from one dense SPD system, by CasADi's generated LDLᵀ loop: expanded to scalar
        # code (SX) it was a seventh of circle's C (82 kB of 570) and of gcc's cold -O0 build,
        # for one small solve per iteration
        P0, q0 = ca.MX.sym("P0", nx, nx), ca.MX.sym("q0", nx)
        fam = p.families[self.initial]
        Jp, rp, lam = ca.MX.sym("Jp", fam.rows, nx), ca.MX.sym("rp", fam.rows), ca.MX.sym("lam")
        H0 = P0 + ca.mtimes(Jp.T, Jp) + lam * ca.DM.eye(nx)
        dx0 = -ca.solve(0.5 * (H0 + H0.T), q0 + ca.mtimes(Jp.T, rp), "ldl")
        first = ca.Function(f"{self.prefix}_chain_x0", [P0, q0, Jp, rp, lam], [dx0])
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("up", nu)
        Ks_, ks_ = ca.SX.sym("K", nu, n), ca.SX.sym("k", nu)
        A_, B_, a_ = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, nu), ca.SX.sym("a", nx)
        du = ca.mtimes(Ks_, ca.vertcat(xs, us)) + ks_
        roll = ca.Function(
            f"{self.prefix}_chain_roll",
            [xs, us, Ks_, ks_, A_, B_, a_],
            [du, ca.mtimes(A_, xs) + ca.mtimes(B_, du) + a_],
        )
        P0m, q0m = ca.MX.sym("P0", nx, nx), ca.MX.sym("q0", nx)
        Jpm, rpm, lm = ca.MX.sym("Jp", fam.rows, nx), ca.MX.sym("rp", fam.rows), ca.MX.sym("lam")
        Km, km = ca.MX.sym("K", nu, n * N), ca.MX.sym("k", nu, N)
        Am, Bm, am = ca.MX.sym("A", nx, nx * N), ca.MX.sym("B", nx, nu * N), ca.MX.sym("a", nx, N)
        x = first(P0m, q0m, Jpm, rpm, lm)
        u = ca.MX.zeros(nu)
        X, Uo = [x], []
        for k in range(N):
            u, x = roll(
                x, u, Km[:, k * n : (k + 1) * n], km[:, k], Am[:, k * nx : (k + 1) * nx],
                Bm[:, k * nu : (k + 1) * nu], am[:, k],
            )  # fmt: skip
            X.append(x)
            Uo.append(u)
        out.append(
            ca.Function(
                f"{self.prefix}_chain_fwd",
                [P0m, q0m, Jpm, rpm, lm, Km, km, Am, Bm, am],
                [ca.horzcat(*X), ca.horzcat(*Uo)],
            )
        )
        return out
