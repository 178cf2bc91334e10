"""acados (SQP-RTI or full SQP, HPIPM) on the very same problem as graphmpc (`graphmpc bench
--baseline acados` / `acados-sqp`), for the ratio to the fastest peer within one run.

The OCP is bench/acados_ocp.py's mapping of the problem (the same symbolic model and factor
families graphmpc compiles); the wheel is found and imported by bench/acados_env.py. The
generated C and its shared library are cached by a hash of the problem, the mode, the wheel and
the mapping's source (in the kernel cache's `acados/`, service/compiler/kernels.py), so only a
first run pays the code generation and the gcc build (3-17 s per shipped problem, measured).

Each tick: X̄ (the stage parameters X̄_k) is the previous plan shifted by round((t - t_prev) /
dt) steps with X̄_0 = x_0 and the tail rolled on under the held last control, or, first, the
rollout of the reference's feed-forward controls (as graphmpc and the IPOPT baseline do); δ
restarts at 0 and u at the shifted controls; acados keeps its own multipliers. realtime: one
SQP-RTI iteration (preparation and feedback in one call, both timed); converge: SQP to tol 1e-4
(at most 50 iterations). The tick time is the wall clock of the whole call, Python interface
included; `solver_ms` is acados' own time_tot.

`python -m bench.acados_baseline problems/circle.yaml --ticks 200` runs graphmpc, IPOPT, acados
SQP-RTI and full SQP interleaved tick by tick (the same load on each) and prints their ratios.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from bench import acados_env, acados_ocp
from bench.acados_io import SolverIO
from bench.acados_ocp import AcadosProblem, UnsupportedError
from bench.casadi_baseline import BaselineResult
from schemas.problem import Problem
from service.compiler import kernels
from service.compiler.kernels import default_cache_dir
from service.obstacles import ObstacleField
from service.reference import ReferenceTrajectory
from service.wire import parse_state

__all__ = ["AcadosMpc", "UnsupportedError", "controller"]

# acados' return codes (acados/utils/types.h: success, NaN detected, max iterations, min step,
# QP failure) as graphmpc's statuses; success is "ok" for one realtime iteration, as graphmpc's
STATUS = {1: "failed", 2: "max_iterations", 3: "failed", 4: "failed"}
OK_STATUSES = ("converged", "ok", "max_iterations")
# The QP as a speed-minded acados user sets it. Tolerances: HPIPM's own (1e-8 and tighter) are
# not reached with a one-sided nonlinear row, whose absent side is acados' ±1e9 (its
# complementarity gap stalls the QP at its 50-iteration cap: on circle.yaml's vCBF 50 QP
# iterations every tick, 7 with 1e-6). HPIPM's SPEED mode, its warm start from the previous
# QP's primal-dual solution (2) and partial condensing to N/4 blocks (qp_solver_cond_N, set per
# problem) together halved acados' own time on circle, rover, multi_ and moving_obstacle (0.65
# -> 0.31 ms, 0.70 -> 0.29, 1.45 -> 0.94, 1.05 -> 0.40; same RMSE and clearance to 1e-6)
QP_OPTIONS = {
    **{f"qp_solver_tol_{k}": 1e-6 for k in ("stat", "eq", "ineq", "comp")},
    "hpipm_mode": "SPEED",
    "qp_solver_warm_start": 2,
}


def cache_dir() -> Path:
    """In the kernel cache: GRAPHMPC_CACHE_DIR/acados, else ~/.cache/graphmpc/kernels/acados."""
    return default_cache_dir() / "acados"


class AcadosMpc:
    """One acados solver of a graphmpc Problem, built (or loaded from the cache) once."""

    def __init__(self, problem: Problem, mode: str = "realtime", options: dict | None = None):
        if mode not in ("realtime", "converge"):
            raise ValueError(f"mode: realtime or converge, got {mode!r}")
        self.problem, self.mode = problem, mode
        self.spec = spec = AcadosProblem(problem)  # raises UnsupportedError naming the factor
        cond = {"qp_solver_cond_N": max(1, spec.N // 4)}
        self.options = {**QP_OPTIONS, **cond, **(options or {})}
        self.N, self.dt, self.m = spec.N, spec.dt, spec.m
        self.components, self.manifolds = spec.components, spec.manifolds
        self.control_names = [(name, c.dim) for name, c in problem.controls.items()]
        self.reference = ReferenceTrajectory.compiled(problem)  # as graphmpc's, generated
        self.obstacles = ObstacleField(problem.obstacles)
        solver, self.build_s, self.cache_hit = self._solver()
        self.solver = solver  # kept alive: the IO below points into its memory
        self.io = SolverIO(solver, spec.nx, spec.m, spec.layout.size, quiet=True)
        self._previous: dict | None = None
        self._params = self._static_parameters()
        # the per-tick numeric maps as native kernels (one ctypes call each, in place): through
        # CasADi's virtual machine the quadrotor's step and retraction cost ~0.3 ms a tick
        lib = kernels.build([spec.step, spec.retract])
        self._step_k, self._retract_k = lib["acados_step"], lib["acados_retract"]
        self._last: tuple | None = None  # X, U, P of the last usable solve (figures)
        self.plan: np.ndarray | None = None  # (N + 1) x D data columns of the last plan

    # ------------------------------------------------------------------------ build
    def _solver(self):
        at = acados_env.acados_template()
        h = hashlib.sha256()
        for part in (
            self.problem.model_dump_json(),
            self.mode,
            repr(sorted(self.options.items())),
            acados_env.WHEEL,
            ca.__version__,
            Path(acados_ocp.__file__).read_text(),
        ):
            h.update(part.encode())
        key = h.hexdigest()[:16]
        name = f"gm{'rti' if self.mode == 'realtime' else 'sqp'}_{key}"
        out = cache_dir() / name
        lib = out / f"libacados_ocp_solver_{name}.so"
        start = time.perf_counter()
        hit = lib.exists()
        with contextlib.redirect_stdout(io.StringIO()):  # acados_template's chatter
            if not hit:
                self._generate(at, name, out)
            ocp = self.spec.ocp(at, name, self.mode, str(out), self.options)
            json_file = str(out / "acados_ocp.json")
            solver = at.AcadosOcpSolver(ocp, json_file=json_file, build=False, generate=False)
        return solver, time.perf_counter() - start, hit

    def _generate(self, at, name: str, out: Path) -> None:
        """Generate and build into a private directory, then move it into place: a concurrent
        build of the same problem (a test beside a bench) never sees a half-written one."""
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f"{name}.", dir=out.parent))
        try:
            ocp = self.spec.ocp(at, name, self.mode, str(tmp), self.options)
            json_file = tmp / "acados_ocp.json"
            at.AcadosOcpSolver.generate(ocp, json_file=str(json_file))
            res = subprocess.run(
                ["make", "ocp_shared_lib"], cwd=tmp, capture_output=True, text=True
            )
            if res.returncode != 0:
                raise RuntimeError(f"acados build failed in {tmp}:\n{res.stderr[-2000:]}")
            data = json.loads(json_file.read_text())
            data["code_export_directory"] = str(out)  # where the solver will load it from
            json_file.write_text(json.dumps(data))
            lib = f"libacados_ocp_solver_{name}.so"
            if out.exists() and not (out / lib).exists():  # a build that died half-way
                shutil.rmtree(out, ignore_errors=True)
            try:
                tmp.rename(out)
            except OSError:  # another process put it there first: use theirs
                if not (out / lib).exists():
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def _static_parameters(self) -> np.ndarray:
        """Per stage k = 0..N the parameter vector's parts that never change: the gates."""
        P = np.zeros((self.N + 1, self.spec.layout.size))
        sl = self.spec.layout.slices
        for fam, j in self.spec.gates:
            for k in fam.steps:
                P[k, j] = 1.0
        if "rate_on" in sl:
            P[1:, sl["rate_on"]] = 1.0
        return P

    # ----------------------------------------------------------------------- numeric
    def _data(self, x: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([self.manifolds[c].to_data(x[c]) for c in self.components])

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from a rollout of the reference."""
        self._previous = None

    def _guess(self, x0: np.ndarray, t: float, ref_controls: np.ndarray):
        """X̄_0..X̄_N (data columns, (N + 1) x D) and u_0..u_{N-1}: the shifted previous plan
        with X̄_0 = x_0, else the rollout of the feed-forward controls."""
        prev, N = self._previous, self.N
        shift = None
        if prev is not None and self.problem.solver.warm_start == "shift":
            s = round((t - prev["t"]) / self.dt)
            if 0 <= s < N:
                shift = s
        xbar = np.empty((N + 1, self.spec.D))
        xbar[0] = x0
        if shift is None:
            U, first = np.asarray(ref_controls[:N], float), 1
        else:
            U = prev["u"][np.minimum(np.arange(N) + shift, N - 1)]
            xbar[1 : N + 1 - shift] = prev["plan"][1 + shift :]
            first = N + 1 - shift
        for k in range(first, N + 1):  # the new tail: roll the model on
            step = self._step_k
            step.inputs[0][:, 0], step.inputs[1][:, 0] = xbar[k - 1], U[k - 1]
            step.inputs[2][...] = t + (k - 1) * self.dt
            step()
            xbar[k] = step.outputs[0][:, 0]
        return xbar, U

    def _parameters(self, t: float, xbar: np.ndarray, targets: dict, ref_controls) -> np.ndarray:
        P = self._params.copy()
        sl, N, mans = self.spec.layout.slices, self.N, self.manifolds
        P[:, sl["t"]] = (t + self.dt * np.arange(N + 1))[:, None]
        P[:, sl["xbar"]] = xbar
        P[:N, sl["xnext"]] = xbar[1:]
        P[N, sl["xnext"]] = xbar[N]
        for c in self.spec.targeted:
            P[:, sl[("target", c)]] = mans[c].to_data_many(targets[c]).T
        if self.spec.has_uref:
            P[:N, sl["uref"]] = ref_controls[:N]
        if "ctx" in sl:
            ctx, layout = self.reference.context(t, self.dt, N + 1), self.spec.context_layout
            P[:, sl["ctx"]] = [
                layout.pack({n: v[..., k] for n, v in ctx.items()}) for k in range(N + 1)
            ]
        if self.spec.obstacle_blocks:
            predicted = self.obstacles.predict(t, self.dt, N + 1)
            for i in self.spec.obstacle_blocks:
                fam = self.spec.families[i]
                block, L = P[:, sl[("obs", i)]], fam.layout
                for name, margin in zip(fam.obstacles, fam.margins, strict=True):
                    pos, vel = predicted[name]
                    block[:, L[f"obstacle.{name}.centre"]] = pos[: N + 1]
                    block[:, L[f"obstacle.{name}.velocity"]] = vel[: N + 1]
                    block[:, L[f"obstacle.{name}.safe"]] = (
                        self.obstacles.tracks[name].radius + margin
                    )
                P[:, sl[("obs", i)]] = block
        return P

    # ------------------------------------------------------------------------- solve
    def solve(self, state: dict[str, list[float]], t: float = 0.0) -> BaselineResult:
        """One tick from x_0 = state at t. The plan's states stay numeric (`plan`, data
        columns) and `states` is left empty: the closed loop flies u_0 only."""
        start = time.perf_counter()
        N, nd, spec = self.N, self.spec.ndelta, self.spec
        x0 = self._data(parse_state(self.problem, state))
        targets = self.reference.window_arrays(t, self.dt, N + 1)
        ref_controls = self.reference.controls_array(targets, N + 1, self.dt)
        xbar, U = self._guess(x0, t, ref_controls)
        P = self._parameters(t, xbar, targets, ref_controls)
        X = np.zeros((N + 1, spec.nx))
        if spec.rate is not None:  # u_{k-1} as state; at k = 0 the rate row is gated off
            X[1:, nd:] = U
            X[0, nd:] = U[0]
        self.io.set_parameters(P)
        self.io.set_guess(X, U)
        self.io.set_initial_state(X[0])
        code = self.io.solve()
        success = "ok" if self.mode == "realtime" else "converged"
        status = success if code == 0 else STATUS.get(code, "failed")
        X, U = self.io.solution()
        if not (np.all(np.isfinite(U)) and np.all(np.isfinite(X))):
            status = "failed"
        ok = status in OK_STATUSES
        if ok:
            r = self._retract_k
            r.inputs[0][...], r.inputs[1][...] = xbar.T, X[:, :nd].T
            r()
            plan = r.outputs[0].T.copy()
            plan[0] = x0
            self.plan = plan
            self._previous = {"t": t, "plan": plan, "u": U.copy()}
            self._last = (X, U, P)
        else:
            self._previous, self._last = None, None
            self.io.reset()
        return BaselineResult(
            controls=U,
            states=[],
            status=status,
            iterations=self.io.iterations(),
            solve_ms=(time.perf_counter() - start) * 1000.0,
            ipopt_ms=self.io.time_tot_ms(),
            message=f"acados status {code}",
            control_names=self.control_names,
        )

    def plan_states(self) -> list[dict[str, list[float]]]:
        """The last plan x_0..x_N in wire form."""
        if self.plan is None:
            return []
        out = []
        for row in self.plan:
            x = {}
            for c, sl in self.spec.data_slices.items():
                man = self.manifolds[c]
                x[c] = man.codec.encode(man.from_data(row[sl]))
            out.append(x)
        return out

    def first_step_barrier(self) -> float:
        """The largest barrier row a (a <= 0 wanted) of the last solve, each at its family's
        first step (as bench.closed_loop.ConstraintFigures reads graphmpc's), positive part."""
        if self._last is None:
            return 0.0
        X, U, P = self._last
        worst, h = 0.0, {}
        for rows, terminal in ((self.spec.stage, False), (self.spec.terminal, True)):
            for j, k in rows.barrier:
                if (terminal, k) not in h:
                    fn = (
                        self.spec.h_e_fn(X[k], P[k])
                        if terminal
                        else self.spec.h_fn(X[k], U[k], P[k])
                    )
                    h[terminal, k] = np.asarray(fn).ravel()
                worst = max(worst, float(h[terminal, k][j]))
        return worst


# ------------------------------------------------------------------------- closed-loop hooks


class _Controller:
    """bench.closed_loop's Controller over an AcadosMpc; `solver_ms` collects acados' own time."""

    def __init__(self, mpc: AcadosMpc):
        self.mpc = mpc
        self.solver_ms: list[float] = []
        self._idx, self._lo, self._hi = mpc.spec.control_bounds()

    def __call__(self, state: dict, t: float) -> tuple:
        res = self.mpc.solve(state, t)
        self.solver_ms.append(res.ipopt_ms)
        # BaselineResult.ok is IPOPT's list; a realtime iteration's "ok" is usable here too
        u = np.asarray(res.controls[0], float) if res.status in OK_STATUSES else None

        def figures() -> dict:  # after the timing: as graphmpc's ConstraintFigures
            plan = res.controls[:, self._idx] if res.controls.size else np.zeros((0, 0))
            over = np.maximum(plan - self._hi, self._lo - plan)
            return {
                "barrier": self.mpc.first_step_barrier(),
                "bounds": float(np.max(over, initial=0.0)),
            }

        return u, res.iterations, res.status, figures


def controller(problem: Problem, mode: str = "realtime") -> _Controller:
    return _Controller(AcadosMpc(problem, mode))


def main(argv: list[str] | None = None) -> int:
    """The controllers tick by tick in turn (closed_loop.run_interleaved): on a shared, loaded
    machine their ratios are then measured under the same load, which one controller after
    the other (as `graphmpc bench` runs them) is not."""
    from bench.closed_loop import CONTROLLERS, Loop, run_interleaved
    from schemas.load import load_problem

    ap = argparse.ArgumentParser(description="acados beside graphmpc and IPOPT, interleaved")
    ap.add_argument("problem", nargs="?", default="problems/circle.yaml")
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument(
        "--controllers",
        nargs="+",
        default=["graphmpc", "casadi", "acados", "acados-sqp"],
        choices=sorted(CONTROLLERS),
    )
    args = ap.parse_args(argv)
    problem = load_problem(args.problem)
    made = {name: CONTROLLERS[name](problem) for name in args.controllers}
    loops = [Loop(problem, ctl, name) for name, ctl in made.items()]
    runs = run_interleaved(loops, args.ticks)
    print(f"{problem.name}, {args.ticks} ticks, interleaved")
    head = f"{'median ms':>9} {'p99 ms':>8} {'own ms':>7} {'rmse':>7} {'clear':>6} {'failed':>6}"
    print(f"  {'controller':<12} {head}")
    first = None
    for name, r in zip(made, runs, strict=True):
        q = r.summary(trajectory=False)
        own = getattr(made[name], "solver_ms", None)
        own_s = f"{np.median(own):7.3f}" if own else f"{'-':>7}"
        clear = q["min_clearance_m"]
        print(
            f"  {name:<12} {q['tick_ms']['median']:9.3f} {q['tick_ms']['p99']:8.3f} {own_s} "
            f"{q['tracking_rmse_m']:7.3f} {'-' if clear is None else f'{clear:.3f}':>6} "
            f"{q['failed_ticks']:>6}"
        )
        first = first or (name, q["tick_ms"]["median"])
    for name, r in zip(made, runs, strict=True):
        med = float(np.median([t.ms for t in r.ticks]))
        print(f"  {first[0]} median / {name} median = {first[1] / med:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
