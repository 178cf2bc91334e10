"""CasADi + IPOPT nonlinear MPC on the very same problem as graphmpc (`graphmpc bench --baseline
casadi`).

What is the same as graphmpc's compiled graph (service/graph.py):
  * horizon N, dt; the reference window (ReferenceTrajectory.window) and its feed-forward
    controls (ReferenceTrajectory.controls); obstacle predictions (ObstacleField.predict);
  * the discrete dynamics (the models' `step`, eq. 10 with zero residual):
        R1 = R0 Exp(w dt),  p1 = p0 + v0 dt - g e3 dt^2/2 + R0 a_b dt^2/2,
        v1 = v0 - g e3 dt + R0 a_b dt
    with a_b = body_accel(u, R0^T v0); for the attitude model w1 = w0 + dt J^-1 (tau - w0 x J w0);
  * the least-squares terms with the same weights, 0.5 (r / sigma)^2: reference (k = 1..N, or
    1..N-1 with a terminal term at N), terminal, control reference (k = 0..N-1), control rate
    (k = 1..N-1). The rotation error is the exact SO(3) log Log(R_ref^T R), computed from the
    quaternion q_ref^* (x) q as 2 atan2(|v|, |w|) v / |v| (hemisphere-corrected);
  * the CBF expressions of service/factors/barrier.py (distance CBF on steps 1..N, vCBF on
    0..N-1 with R, p, v of step k and u_k, geofence on 1..N; same alpha, gamma, margins, cylinder
    projection).

What differs, on purpose (this is the textbook NMPC transcription):
  * dynamics are hard equality constraints (multiple shooting) and x_0 is a parameter, not the
    eq. (11) / P_0 priors; control bounds are IPOPT box bounds, not the eq. (12) hinge; each CBF
    is a hard inequality f >= 0 where graphmpc penalises max(-f, 0) / sigma;
  * the attitude is a unit quaternion [w, x, y, z] per step (4 variables, 4 equalities); its Exp
    uses sqrt(|phi|^2 + eps) so the expression and its derivatives stay finite at phi = 0;
  * IPOPT with exact Hessians (CasADi SX AD) solves each tick to tol (not a fixed iteration count).

Options: `soft_barriers=True` replaces each hard CBF by a slack s >= 0, f + s >= 0 with cost
0.5 (s / sigma)^2, which is graphmpc's hinge exactly (same objective, different solver);
`jit=True` compiles the NLP functions with gcc at build time (~10 s at -O1): their evaluation
gets ~3x faster, but on circle.yaml it is only ~25 % of IPOPT's time, so ticks gain <= ~10 %.
The warm start shifts the previous primal and dual solution by round((t - t_prev) / dt) steps
and rolls the model on under the held last control for the new tail; a first solve (or one after
`reset()`) starts from the rollout of the reference's feed-forward controls, as graphmpc does.

Run `python -m bench.casadi_baseline problems/circle.yaml --ticks 200` for a closed-loop timing.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from schemas.messages import ObstacleUpdate
from schemas.problem import (
    CbfFactor,
    ControlBoundsFactor,
    ControlRateFactor,
    ControlReferenceFactor,
    GeofenceFactor,
    Problem,
    QuadrotorModel,
    ReferenceFactor,
    RigidBodyAttitudeModel,
    TerminalFactor,
    UniversalModel,
    VcbfFactor,
    manifold_ambient,
    manifold_dim,
)
from service.errors import InputError
from service.factors.noise import sigmas
from service.manifolds import matrix_to_quat, quat_to_matrix
from service.models import make_model
from service.obstacles import ObstacleField
from service.reference import ReferenceTrajectory
from service.wire import parse_state

EPS_EXP = 1e-14  # under the sqrt of |phi|^2 in Exp and of |v|^2 in Log: exact to ~1e-7 rad
EPS_DIST = 1e-12  # under the sqrt of the obstacle distance (graphmpc clamps d at 1e-6)

IPOPT_STATUS = {
    "Solve_Succeeded": "converged",
    "Solved_To_Acceptable_Level": "acceptable",
    "Maximum_Iterations_Exceeded": "max_iterations",
    "Maximum_CpuTime_Exceeded": "deadline",
    "Maximum_WallTime_Exceeded": "deadline",
    "Infeasible_Problem_Detected": "infeasible",
}
# statuses whose controls are IPOPT's iterate (as graphmpc's OK_STATUSES: usable, maybe inexact)
OK_STATUSES = ("converged", "acceptable", "max_iterations", "deadline")


@dataclass
class BaselineResult:
    """One tick of the baseline, shaped like the parts of a graphmpc Solution the bench uses."""

    controls: np.ndarray  # (N, m), u_0..u_{N-1} stacked in the model's order
    states: list[dict[str, list[float]]]  # x_0..x_N; SO3 as a quaternion [w, x, y, z], w >= 0
    status: str  # converged | acceptable | max_iterations | deadline | infeasible | failed | ...
    iterations: int
    solve_ms: float  # wall time of the whole solve() call
    ipopt_ms: float = 0.0  # IPOPT's own wall time (inside solve_ms)
    cost: float | None = None  # 0.5 sum (r / sigma)^2 of the least-squares terms
    message: str = ""  # IPOPT's return_status, or why there was no solve
    control_names: list[tuple[str, int]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """A usable control: IPOPT converged or stopped at its iteration / wall-time cap."""
        return self.status in OK_STATUSES

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "acceptable")

    def control(self, k: int = 0) -> dict[str, list[float]]:
        """u_k keyed by control name, as Solution.controls[k]."""
        out, i = {}, 0
        for name, dim in self.control_names:
            out[name] = [float(x) for x in self.controls[k, i : i + dim]]
            i += dim
        return out


# ------------------------------------------------------------------------ casadi rotation helpers


def quat_mul(a, b):
    """Hamilton product of [w, x, y, z] quaternions."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return ca.vertcat(
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q):
    return ca.vertcat(q[0], -q[1], -q[2], -q[3])


def quat_exp(phi):
    """Exp of a rotation vector as a unit quaternion; smooth at phi = 0 (sqrt of |phi|^2 + eps)."""
    th = ca.sqrt(ca.dot(phi, phi) + EPS_EXP)
    return ca.vertcat(ca.cos(0.5 * th), (ca.sin(0.5 * th) / th) * phi)


def quat_log(q):
    """The SO(3) log (rotation vector, angle in [0, pi]) of the rotation of q (any norm)."""
    sgn = ca.if_else(q[0] >= 0, 1.0, -1.0)
    w = sgn * q[0]
    v = sgn * q[1:4]
    nv = ca.sqrt(ca.dot(v, v) + EPS_EXP)
    return (2.0 * ca.atan2(nv, w) / nv) * v


def quat_to_rot(q):
    """Rotation matrix of a unit quaternion [w, x, y, z]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


# ------------------------------------------------------------------------------ model dynamics


class _Layout:
    """Where each state component sits in the stacked state vector (SO3 as 4 quaternion slots)."""

    def __init__(self, state: dict[str, str]):
        self.slices: dict[str, slice] = {}
        self.manifolds = dict(state)
        i = 0
        for name, man in state.items():
            if man not in ("SO3",) and not man.startswith("R"):
                raise NotImplementedError(f"casadi baseline: manifold {man} is not supported")
            n = manifold_ambient(man)
            self.slices[name] = slice(i, i + n)
            i += n
        self.nx = i

    def get(self, x, name: str):
        sl = self.slices[name]
        return x[sl.start : sl.stop]

    def pack(self, values: dict[str, object]) -> np.ndarray:
        """Component values (SO3 as 3x3 matrix or quaternion) -> stacked numpy state."""
        out = np.zeros(self.nx)
        for name, sl in self.slices.items():
            v = values[name]
            if self.manifolds[name] == "SO3":
                a = np.asarray(v, float)
                v = matrix_to_quat(a) if a.shape == (3, 3) else a / np.linalg.norm(a)
            out[sl] = np.asarray(v, float)
        return out

    def unpack(self, x: np.ndarray) -> dict[str, list[float]]:
        out = {}
        for name, sl in self.slices.items():
            v = np.asarray(x[sl], float)
            if self.manifolds[name] == "SO3":
                n = np.linalg.norm(v)
                v = v / n if n > 0 else v
                if v[0] < 0:
                    v = -v
            out[name] = [float(c) for c in v]
        return out


class _Dynamics:
    """The model's discrete step and world acceleration as casadi expressions."""

    def __init__(self, spec, layout: _Layout, dt: float):
        self.spec = spec
        self.layout = layout
        self.dt = dt

    def body_accel(self, u, b):
        s = self.spec
        if isinstance(s, QuadrotorModel):
            d, m = s.drag, s.mass
            return ca.vertcat(-d[0] * b[0] / m, -d[1] * b[1] / m, (u[3] - d[2] * b[2]) / m)
        if isinstance(s, UniversalModel):
            return u[3:6]
        raise TypeError(type(s).__name__)

    def accel_world(self, x, u):
        """a_w = -g e3 + R a_b(u, R^T v): the vCBF's acceleration."""
        L = self.layout
        R = quat_to_rot(L.get(x, "R"))
        v = L.get(x, "v")
        return R @ self.body_accel(u, R.T @ v) - ca.vertcat(0, 0, self.spec.gravity)

    def step(self, x, u):
        L, dt = self.layout, self.dt
        q = L.get(x, "R")
        if isinstance(self.spec, RigidBodyAttitudeModel):
            w = L.get(x, "omega")
            J = np.array(self.spec.inertia, float)
            Jw = ca.vertcat(J[0] * w[0], J[1] * w[1], J[2] * w[2])
            rhs = u - ca.cross(w, Jw)
            w1 = w + dt * ca.vertcat(rhs[0] / J[0], rhs[1] / J[1], rhs[2] / J[2])
            parts = {"R": quat_mul(q, quat_exp(w * dt)), "omega": w1}
        else:
            p, v = L.get(x, "p"), L.get(x, "v")
            R = quat_to_rot(q)
            ra = R @ self.body_accel(u, R.T @ v)
            ge3 = ca.vertcat(0, 0, self.spec.gravity)
            parts = {
                "R": quat_mul(q, quat_exp(u[0:3] * dt)),
                "p": p + v * dt - 0.5 * dt * dt * ge3 + (0.5 * dt * dt) * ra,
                "v": v - dt * ge3 + dt * ra,
            }
        return ca.vertcat(*[parts[name] for name in L.slices])


def _error(layout: _Layout, name: str, x, xref):
    """x ⊟ x_ref for one component: Log(R_ref^T R) for SO3, the difference for R^n."""
    a, b = layout.get(x, name), layout.get(xref, name)
    if layout.manifolds[name] == "SO3":
        return quat_log(quat_mul(quat_conj(b), a))
    return a - b


# ---------------------------------------------------------------------------------- barriers


def _project(vec, cylinder: bool):
    return ca.vertcat(vec[0], vec[1], 0) if cylinder else vec


def distance_cbf(p, v, center, velocity, d_safe, alpha: float, cylinder: bool):
    """Eq. (19): alpha (1/d_safe - 1/d) + q^T w / d^3 (>= 0 is safe)."""
    q = _project(p - center, cylinder)
    w = _project(v - velocity, cylinder)
    d = ca.sqrt(ca.dot(q, q) + EPS_DIST)
    return alpha * (1.0 / d_safe - 1.0 / d) + ca.dot(q, w) / (d * d * d)


def vcbf(p, v, aw, center, velocity, d_safe, alpha: float, gamma: float, cylinder: bool):
    """Eqs. (20)-(22) as in service/factors/barrier.py: hdot + alpha h (>= 0 is safe)."""
    q = _project(p - center, cylinder)
    w = _project(v - velocity, cylinder)
    a = _project(aw, cylinder)
    d = ca.sqrt(ca.dot(q, q) + EPS_DIST)
    n = q / d
    s = ca.dot(n, w)
    h = 1.0 / d_safe - 1.0 / d + gamma * s
    hdot = s / (d * d) + gamma * (ca.dot(w, w) - s * s) / d + gamma * ca.dot(n, a)
    return hdot + alpha * h


def geofence_cbf(p, v, normal: np.ndarray, offset: float, margin: float, alpha: float):
    """Fig. 3b: alpha (off - n^T p) - n^T v with n unit and off = offset/|n| - margin."""
    nrm = float(np.linalg.norm(normal))
    n = np.asarray(normal, float) / nrm
    off = offset / nrm - margin
    return alpha * (off - ca.dot(n, p)) - ca.dot(n, v)


# ---------------------------------------------------------------------------------- the MPC


def ipopt_options(
    max_iter: int = 100,
    tol: float = 1e-4,
    acceptable_tol: float = 1e-3,
    linear_solver: str = "mumps",
    max_wall_time: float | None = None,
) -> dict:
    opts = {
        "print_level": 0,
        "sb": "yes",
        "linear_solver": linear_solver,
        "max_iter": max_iter,
        "tol": tol,
        "acceptable_tol": acceptable_tol,
        "acceptable_iter": 3,
        "acceptable_constr_viol_tol": 1e-4,
        "constr_viol_tol": 1e-6,
        "mu_strategy": "adaptive",
        "warm_start_init_point": "yes",
        "warm_start_bound_push": 1e-6,
        "warm_start_bound_frac": 1e-6,
        "warm_start_slack_bound_push": 1e-6,
        "warm_start_slack_bound_frac": 1e-6,
        "warm_start_mult_bound_push": 1e-6,
        "hessian_approximation": "exact",
    }
    if max_wall_time is not None:
        opts["max_wall_time"] = max_wall_time
    return opts


class CasadiMpc:
    """Multiple-shooting NMPC of a graphmpc Problem, built once; one IPOPT solve per tick.

    Decision vector: per step k = 0..N-1 the block [u_k, x_{k+1}(, slacks_k)], x = [q, p, v] (or
    [q, omega]); parameters: x_0, x_ref 1..N, u_ref 0..N-1, per obstacle radius, centres and
    velocities 0..N. Constraints, per step k: dynamics x_{k+1} - f(x_k, u_k) = 0, vCBF(x_k, u_k),
    CBF(x_{k+1}), geofence(x_{k+1}) >= 0; control bounds (when the problem has a control_bounds
    factor, as graphmpc) are box bounds on u.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        max_iter: int = 100,
        tol: float = 1e-4,
        acceptable_tol: float = 1e-3,
        linear_solver: str = "mumps",
        dual_warm_start: bool = True,
        jit: bool = False,
        jit_flags: tuple[str, ...] = ("-O1",),
        soft_barriers: bool = False,
        ipopt: dict | None = None,
    ):
        if isinstance(problem.model, RigidBodyAttitudeModel) and any(
            isinstance(f, CbfFactor | VcbfFactor | GeofenceFactor) for f in problem.factors
        ):
            raise NotImplementedError("casadi baseline: barriers need a model with p and v")
        self.problem = problem
        self.N = N = problem.horizon.steps
        self.dt = dt = problem.horizon.dt
        self.model = make_model(problem.model)
        self.layout = L = _Layout(problem.state)
        self.nx = nx = L.nx
        self.m = m = problem.control_dim
        self.control_names = [(name, spec.dim) for name, spec in problem.controls.items()]
        self.reference = ReferenceTrajectory(problem)
        self.obstacles = ObstacleField(problem.obstacles)
        self.dual_warm_start = dual_warm_start
        self._dyn = _Dynamics(problem.model, L, dt)
        self._previous: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None

        # ---- symbols: x_0 and the reference / obstacle data are parameters
        X0 = ca.SX.sym("x0", nx)
        XR = [ca.SX.sym(f"xref{k}", nx) for k in range(N + 1)]
        UR = [ca.SX.sym(f"uref{k}", m) for k in range(N)]
        U = [ca.SX.sym(f"u{k}", m) for k in range(N)]
        X = [X0] + [ca.SX.sym(f"x{k}", nx) for k in range(1, N + 1)]
        self._obstacle_names = self._barrier_obstacles()
        OC = {n: [ca.SX.sym(f"c_{n}_{k}", 3) for k in range(N + 1)] for n in self._obstacle_names}
        OV = {n: [ca.SX.sym(f"w_{n}_{k}", 3) for k in range(N + 1)] for n in self._obstacle_names}
        ORAD = {n: ca.SX.sym(f"r_{n}") for n in self._obstacle_names}

        # ---- cost: the least-squares terms with graphmpc's sigmas
        cost = 0
        ref: ReferenceFactor | None = problem.factor("reference")
        term: TerminalFactor | None = problem.factor("terminal")
        for k in range(1, N + 1):
            spec = term if (k == N and term is not None) else ref
            if spec is None:
                continue
            for c, s in spec.sigma.items():
                e = _error(L, c, X[k], XR[k])
                cost += 0.5 * ca.sumsqr(e / ca.DM(sigmas(s, manifold_dim(problem.state[c]))))
        cref: ControlReferenceFactor | None = problem.factor("control_reference")
        if cref is not None:
            sig = ca.DM(sigmas(cref.sigma, m))
            for k in range(N):
                cost += 0.5 * ca.sumsqr((U[k] - UR[k]) / sig)
        rate: ControlRateFactor | None = problem.factor("control_rate")
        if rate is not None:
            sig = ca.DM(sigmas(rate.sigma, m))
            for k in range(1, N):
                cost += 0.5 * ca.sumsqr((U[k] - U[k - 1]) / sig)

        # ---- constraints, one equally sized block per step k = 0..N-1 so a shift moves blocks:
        # dynamics x_{k+1} = f(x_k, u_k), vCBF(x_k, u_k), CBF(x_{k+1}), geofence(x_{k+1})
        f_step = self._dyn.step
        by_name = {o.name: o for o in problem.obstacles}
        blocks, lbg, ubg, S = [], [], [], []
        slack_cost = 0
        self.g_names: list[str] = []  # per constraint row, named as graphmpc's factors
        for k in range(N):
            rows = [X[k + 1] - f_step(X[k], U[k])]
            barrier_rows, barrier_sigma = [], []
            lo, hi = [0.0] * nx, [0.0] * nx
            self.g_names += [f"dynamics[{k}]"] * nx
            for spec in problem.factors:
                if isinstance(spec, CbfFactor | VcbfFactor):
                    for name in spec.obstacles or list(by_name):
                        cyl = by_name[name].shape == "cylinder"
                        ds = ORAD[name] + spec.margin
                        if isinstance(spec, CbfFactor):
                            j = k + 1
                            xj = X[j]
                            g = distance_cbf(
                                L.get(xj, "p"), L.get(xj, "v"), OC[name][j], OV[name][j], ds,
                                spec.alpha, cyl,
                            )  # fmt: skip
                            self.g_names.append(f"cbf[{name}][{j}]")
                        else:
                            xk = X[k]
                            aw = self._dyn.accel_world(xk, U[k])
                            g = vcbf(
                                L.get(xk, "p"), L.get(xk, "v"), aw, OC[name][k], OV[name][k], ds,
                                spec.alpha, spec.gamma, cyl,
                            )  # fmt: skip
                            self.g_names.append(f"vcbf[{name}][{k}]")
                        barrier_rows.append(g)
                        barrier_sigma.append(spec.sigma)
                        lo.append(0.0)
                        hi.append(math.inf)
                elif isinstance(spec, GeofenceFactor):
                    xj = X[k + 1]
                    for gi, hs in enumerate(problem.geofence.halfspaces()):  # type: ignore[union-attr]
                        g = geofence_cbf(
                            L.get(xj, "p"), L.get(xj, "v"), np.array(hs.normal, float),
                            hs.offset, spec.margin, spec.alpha,
                        )  # fmt: skip
                        self.g_names.append(f"geofence[{gi}][{k + 1}]")
                        barrier_rows.append(g)
                        barrier_sigma.append(spec.sigma)
                        lo.append(0.0)
                        hi.append(math.inf)
            if soft_barriers and barrier_rows:
                # graphmpc's hinge 0.5 (max(-f, 0) / sigma)^2 exactly: f + s >= 0, s >= 0
                S.append(ca.SX.sym(f"s{k}", len(barrier_rows)))
                barrier_rows = [g + S[k][i] for i, g in enumerate(barrier_rows)]
                slack_cost += 0.5 * ca.sumsqr(S[k] / ca.DM(barrier_sigma))
            else:
                S.append(ca.SX(0, 1))
            blocks.append(ca.vertcat(*rows, *barrier_rows))
            lbg += lo
            ubg += hi
        self.block_g = len(lbg) // N
        self.ns = ns = S[0].shape[0]  # slacks per block (0 unless soft_barriers)

        # ---- decision vector, one block per step: [u_k, x_{k+1}, slacks_k]
        w = ca.vertcat(*[ca.vertcat(U[k], X[k + 1], S[k]) for k in range(N)])
        self.block_w = m + nx + ns
        params = [X0] + XR[1:] + UR
        for n in self._obstacle_names:
            params += [ORAD[n]] + OC[n] + OV[n]
        P = ca.vertcat(*params)
        self.np = P.shape[0]

        lo_u, hi_u = np.full(m, -np.inf), np.full(m, np.inf)
        bounds: ControlBoundsFactor | None = problem.factor("control_bounds")
        if bounds is not None:
            i = 0
            for spec_c in problem.controls.values():
                if spec_c.min is not None:
                    lo_u[i : i + spec_c.dim] = spec_c.min
                if spec_c.max is not None:
                    hi_u[i : i + spec_c.dim] = spec_c.max
                i += spec_c.dim
        self.u_lo, self.u_hi = lo_u, hi_u
        blk_lo = np.concatenate([lo_u, np.full(nx, -np.inf), np.zeros(ns)])
        blk_hi = np.concatenate([hi_u, np.full(nx, np.inf), np.full(ns, np.inf)])
        self.lbx, self.ubx = np.tile(blk_lo, N), np.tile(blk_hi, N)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)

        cfg = problem.solver
        wall = cfg.deadline_ms / 1000.0 if cfg.deadline_ms else None
        opts = {"ipopt": ipopt_options(max_iter, tol, acceptable_tol, linear_solver, wall)}
        if ipopt:
            opts["ipopt"].update(ipopt)
        opts["print_time"] = False
        opts["record_time"] = True
        opts["calc_lam_p"] = False
        opts["error_on_fail"] = False
        if jit:
            opts["jit"] = True
            opts["compiler"] = "shell"
            opts["jit_options"] = {"flags": list(jit_flags), "verbose": False}
        nlp = {"x": w, "p": P, "f": cost + slack_cost, "g": ca.vertcat(*blocks)}
        self.solver = ca.nlpsol("graphmpc_baseline", "ipopt", nlp, opts)
        self._cost = ca.Function("cost", [w, P], [cost])
        self._g = ca.Function("g", [w, P], [nlp["g"]])
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", m)
        self._step = ca.Function("step", [xs, us], [f_step(xs, us)])
        self.n_w, self.n_g = w.shape[0], len(lbg)

    # ------------------------------------------------------------------------------ inputs
    def _barrier_obstacles(self) -> list[str]:
        names: list[str] = []
        for f in self.problem.factors:
            if isinstance(f, CbfFactor | VcbfFactor):
                for n in f.obstacles or [o.name for o in self.problem.obstacles]:
                    if n not in names:
                        names.append(n)
        return names

    def set_obstacles(self, updates: list[ObstacleUpdate]) -> None:
        self.obstacles.apply(updates)

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from a rollout of the reference."""
        self._previous = None

    # ------------------------------------------------------------------------------- solve
    def solve(
        self,
        state: dict[str, list[float]],
        t: float = 0.0,
        obstacles: list[ObstacleUpdate] | None = None,
        reference: list[dict[str, list[float]]] | None = None,
    ) -> BaselineResult:
        """One tick from x_0 = state at time t; `obstacles` and `reference` override as graphmpc's
        Solver.solve (this solve only). A NaN/inf state gives status invalid_state."""
        start = time.perf_counter()
        N, dt = self.N, self.dt
        try:
            x0_parsed = parse_state(self.problem, state)
        except InputError as e:
            if e.code != "non_finite":
                raise
            return self._failed("invalid_state", e.message, start)
        x0 = self.layout.pack(x0_parsed)
        if reference is not None:
            ref_states = self._parse_reference(reference)
        else:
            ref_states = self.reference.window(t, dt, N + 1)
        ref_controls = self.reference.controls(ref_states, dt)
        params = self._parameters(x0, t, ref_states, ref_controls, obstacles)
        w0, lam_g0, lam_x0 = self._initial_guess(x0, t, ref_controls)
        args = {
            "x0": w0,
            "p": params,
            "lbx": self.lbx,
            "ubx": self.ubx,
            "lbg": self.lbg,
            "ubg": self.ubg,
        }
        if self.dual_warm_start:
            args["lam_g0"] = lam_g0
            args["lam_x0"] = lam_x0
        try:
            sol = self.solver(**args)
        except RuntimeError as e:  # evaluation errors surface here
            self._previous = None
            return self._failed("failed", str(e).splitlines()[0], start)
        stats = self.solver.stats()
        raw = str(stats.get("return_status", "unknown"))
        status = IPOPT_STATUS.get(raw, "failed")
        w = np.asarray(sol["x"], float).ravel()
        finite = bool(np.all(np.isfinite(w)))
        if finite and status in OK_STATUSES:
            self._previous = (
                t,
                w,
                np.asarray(sol["lam_g"], float).ravel(),
                np.asarray(sol["lam_x"], float).ravel(),
            )
        else:
            self._previous = None
        if not finite:
            w = w0
            status = "failed"
        blocks = w.reshape(N, self.block_w)
        controls = np.clip(blocks[:, : self.m], self.u_lo, self.u_hi)
        xs = [x0] + [blocks[k, self.m : self.m + self.nx] for k in range(N)]
        cost = float(sol["f"]) if math.isfinite(float(sol["f"])) else None
        return BaselineResult(
            controls=controls,
            states=[self.layout.unpack(x) for x in xs],
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            solve_ms=(time.perf_counter() - start) * 1000.0,
            ipopt_ms=float(stats.get("t_wall_total", 0.0)) * 1000.0,
            cost=cost,
            message=raw,
            control_names=self.control_names,
        )

    # --------------------------------------------------------------------------- internals
    def _parse_reference(self, reference: list[dict[str, list[float]]]) -> list[dict]:
        if len(reference) != self.N + 1:
            raise InputError("invalid_request", f"reference needs {self.N + 1} states", "reference")
        out = []
        for k, r in enumerate(reference):
            parsed = parse_state(self.problem, r, f"reference[{k}]")
            out.append(
                {
                    c: quat_to_matrix(v) if self.problem.state[c] == "SO3" else v
                    for c, v in parsed.items()
                }
            )
        return out

    def _parameters(self, x0, t, ref_states, ref_controls, overrides) -> np.ndarray:
        N, dt = self.N, self.dt
        parts = [x0]
        parts += [self.layout.pack(ref_states[k]) for k in range(1, N + 1)]
        parts += [np.asarray(u, float) for u in ref_controls]
        if self._obstacle_names:
            fld = self.obstacles
            if overrides:
                fld = ObstacleField(self.problem.obstacles)
                fld.tracks = {n: type(tr)(**vars(tr)) for n, tr in self.obstacles.tracks.items()}
                fld.apply(overrides)
            predicted = fld.predict(t, dt, N + 1)
            for n in self._obstacle_names:
                pos, vel = predicted[n]
                parts += [np.array([fld.tracks[n].radius]), pos.ravel(), vel.ravel()]
        return np.concatenate(parts)

    def _initial_guess(self, x0, t, ref_controls):
        """Shifted previous solution (primal and duals), else a rollout of the feed-forward."""
        N, m = self.N, self.m
        shift = None
        if self._previous is not None and self.problem.solver.warm_start == "shift":
            t_prev, w_prev, lg_prev, lx_prev = self._previous
            s = round((t - t_prev) / self.dt)
            if 0 <= s < N:
                shift = s
        if shift is None:
            us = [np.asarray(u, float) for u in ref_controls]
            x = x0
            w = np.empty((N, self.block_w))
            for k in range(N):
                x = np.asarray(self._step(x, us[k]), float).ravel()
                w[k, :m], w[k, m : m + self.nx] = us[k], x
            w[:, m + self.nx :] = 0.0
            return w.ravel(), np.zeros(self.n_g), np.zeros(self.n_w)
        src = np.minimum(np.arange(N) + shift, N - 1)
        w = w_prev.reshape(N, self.block_w)[src].copy()
        lg = lg_prev.reshape(N, self.block_g)[src].ravel()
        lx = lx_prev.reshape(N, self.block_w)[src].ravel()
        # the shifted-in tail: hold the last control, roll the model on
        for k in range(N - shift, N):
            x_prev = w[k - 1, m : m + self.nx] if k > 0 else x0
            w[k, m : m + self.nx] = np.asarray(self._step(x_prev, w[k, :m]), float).ravel()
        return w.ravel(), lg, lx

    def _failed(self, status: str, message: str, start: float) -> BaselineResult:
        return BaselineResult(
            controls=np.zeros((0, self.m)),
            states=[],
            status=status,
            iterations=0,
            solve_ms=(time.perf_counter() - start) * 1000.0,
            message=message,
            control_names=self.control_names,
        )


# ------------------------------------------------------------------------- closed-loop timing


def closed_loop(mpc: CasadiMpc, ticks: int) -> dict[str, object]:
    """Run `ticks` receding-horizon steps against the model's own `step` as the plant."""
    problem = mpc.problem
    model, dt = mpc.model, mpc.dt
    st = {k: list(v) for k, v in problem.initial_state.items()}
    R = quat_to_matrix(st["R"])
    has_p = "p" in problem.state
    pos = np.array(st["p"], float) if has_p else None
    vel = np.array(st["v"] if has_p else st["omega"], float)
    ms, ipopt_ms, iters, errs, statuses = [], [], [], [], {}
    clearance = math.inf
    obstacles = {o.name: o for o in problem.obstacles}
    for i in range(ticks):
        t = i * dt
        if has_p:
            state = {"R": matrix_to_quat(R), "p": list(pos), "v": list(vel)}
        else:
            state = {"R": matrix_to_quat(R), "omega": list(vel)}
        res = mpc.solve(state, t)
        ms.append(res.solve_ms)
        ipopt_ms.append(res.ipopt_ms)
        iters.append(res.iterations)
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if res.controls.shape[0] == 0:
            break
        u = res.controls[0]
        if has_p:
            R, pos, vel = model.step(R, pos, vel, u, dt)
            errs.append(float(np.linalg.norm(pos - mpc.reference.kinematics(t + dt).p)))
            for name, (c, _) in mpc.obstacles.predict(t + dt, dt, 1).items():
                o = obstacles[name]
                q = pos - c[0]
                if o.shape == "cylinder":
                    q[2] = 0.0
                clearance = min(clearance, float(np.linalg.norm(q)) - o.radius)
        else:
            R, vel = model.step(R, vel, u, dt)
    return {
        "ticks": len(ms),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "median_ipopt_ms": float(np.median(ipopt_ms)),
        "median_iterations": float(np.median(iters)),
        "mean_iterations": float(np.mean(iters)),
        "max_iterations": int(np.max(iters)),
        "rmse_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else None,
        "min_clearance_m": clearance if math.isfinite(clearance) else None,
        "statuses": statuses,
    }


def main(argv: list[str] | None = None) -> int:
    from schemas.load import load_problem

    ap = argparse.ArgumentParser(description="closed-loop timing of the CasADi/IPOPT baseline")
    ap.add_argument("problem", nargs="?", default="problems/circle.yaml")
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--jit", action="store_true", help="compile the NLP functions with gcc")
    ap.add_argument("--no-dual-warm-start", action="store_true")
    ap.add_argument("--linear-solver", default="mumps")
    args = ap.parse_args(argv)
    problem = load_problem(args.problem)
    t0 = time.perf_counter()
    mpc = CasadiMpc(
        problem,
        jit=args.jit,
        dual_warm_start=not args.no_dual_warm_start,
        linear_solver=args.linear_solver,
    )
    build_s = time.perf_counter() - t0
    out = closed_loop(mpc, args.ticks)
    print(f"build {build_s:.2f} s; variables {mpc.n_w}, constraints {mpc.n_g}")
    for k, v in out.items():
        print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
