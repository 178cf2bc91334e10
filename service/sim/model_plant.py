"""A plant for any model: the problem's own continuous dynamics, integrated by RK4 on the manifold.

The bench's closed loop and the simulator's in-process vehicle (`graphmpc run` of a model PX4
does not fly) both drive this plant; bench/plant.py re-exports it.

Each substep of length h is one Runge-Kutta-Munthe-Kaas step (RKMK4, service/rkmk.py: the
step the solver's symbolic model takes too) in the right-trivialised tangent space, i.e.
classical RK4 on the tangent with the stages evaluated at retracted points, each pulled back by
dexp⁻¹, with f the model's tangent velocity per component (the same expressions the solver
discretises), ⊞ the manifold's retraction X Exp(δ) and [·, ·]
its Lie bracket (zero on R<n> and SO2). Without the dexp⁻¹ terms the scheme is only second order
once the body velocity turns (a lagged body rate); with them it is fourth order on every group,
and exact for a constant body twist (a unicycle at constant v, w) and for polynomial motion up
to degree four (a double integrator under a held force).

Substeps: 4 per horizon step by default, as the eq. (24) plant the bench used before, so its
numbers stay comparable: at dt = 0.05 s (h = 12.5 ms) and rates of a few rad/s, RK4's local
error ~(h λ)^5 / 120 is ~1e-9, far below the model mismatch and discretisation error the closed
loop measures; more substeps only cost plant time (outside the timed solve). With a rate lag the
substep is also kept <= tau / 4, inside RK4's stability region for the lag's pole with margin.

The right side is the model's expressions lowered to one CasADi function (service.compiler.model,
no code generation: a plant with a changed parameter costs no compile), evaluated at numbers.

Mismatch on purpose, all in the plant only (the solver keeps the file's model):
  * `parameters` {name: value} replaces model parameters (a heavier boat: {"m": 12}); preset
    models use their expansion's names (quadrotor: m, g, D).
  * controls act as an actuator would: clipped into the controls' min/max, and counted
    (`clipped`: steps whose command had to move, `steps`: all), as the MAVSDK bridge projects.

Disturbances, kept from the eq. (24) plant and defined for any model with a position:
  * `rate_time_constant` (tau): the *rate controls* (a control that is a rotation component's
    tangent velocity verbatim, e.g. the quadrotor's `R: omega`) reach the dynamics through a
    first-order lag u' = (u_cmd - u) / tau, integrated with the state; a model without rate
    controls lags every control. The lag state starts at zero for rate controls (the vehicle
    starts at rest) and at the first command for any other control.
  * `wind` (a current, for a boat): when the position's derivative is a state (p: v), v's
    derivative is evaluated at the air-relative velocity v - wind, every other component at x
    itself; for eq. (24) this is exactly -R D R^T (v - wind) / m, and a model whose f_v does not
    read v feels no wind. A kinematic model (the position's rate is an expression: a rover's body
    twist, a boat's body velocities) is carried along: the world velocity `wind` is added to its
    position's rate (rotated into the body frame for SE2/SE3 twists).
  * `noise_std`: a zero-order-hold white acceleration on the velocity component per substep.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import casadi as ca
import numpy as np

from schemas.problem import Problem
from service import rkmk
from service.compiler import kernels
from service.compiler.model import SymbolicModel
from service.manifolds import manifold

DEFAULT_SUBSTEPS = 4
_LAG = ("lag",)  # the actuator lag's key in the integrated state (no component name is a tuple)
CLIP_EPS = 1e-9  # a command outside its bound by more than this counts as clipped


def rate_controls(problem: Problem) -> list[str]:
    """Controls that are a rotation component's tangent velocity verbatim (`R: omega`)."""
    dyn = problem.expression_model.dynamics
    out = []
    for c, man in problem.state.items():
        f = dyn.get(c)
        if man in ("SO2", "SO3") and isinstance(f, str) and f.strip() in problem.controls:
            out.append(f.strip())
    return out


def parse_parameter(text: str) -> tuple[str, float | list[float]]:
    """`NAME=VALUE` (a number or a comma-separated vector, brackets optional) -> (name, value);
    ValueError saying what it expected."""
    name, sep, value = text.partition("=")
    name, value = name.strip(), value.strip().strip("[]")
    if not sep or not name or not value:
        raise ValueError(f"expected NAME=VALUE (e.g. m=12 or current=0.2,0), got {text!r}")
    try:
        numbers = [float(v) for v in value.split(",")]
    except ValueError:
        raise ValueError(f"{name}: expected a number or numbers separated by commas") from None
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"{name}: values must be finite")
    return name, numbers[0] if len(numbers) == 1 and "," not in value else numbers


def _overridden(problem: Problem, parameters: dict[str, object]) -> dict[str, np.ndarray]:
    """The model's parameters with `parameters` replacing some, shapes checked."""
    own = {n: np.asarray(v, dtype=float) for n, v in problem.expression_model.parameters.items()}
    for name, value in parameters.items():
        if name not in own:
            names = ", ".join(own) or "none"
            raise ValueError(
                f"--plant {name}: model {problem.name} has no parameter {name!r} "
                f"(its parameters: {names})"
            )
        v = np.asarray(value, dtype=float)
        if v.size == 1 and own[name].size == 1:
            v = v.reshape(own[name].shape)
        if v.shape != own[name].shape:
            raise ValueError(
                f"--plant {name}: needs shape {own[name].shape} like the model's, got {v.shape}"
            )
        own[name] = v
    return own


class ContinuousDynamics:
    """The model's tangent velocity at numeric points, one CasADi function (no codegen)."""

    def __init__(self, problem: Problem, parameters: dict[str, object] | None = None) -> None:
        model = SymbolicModel(problem)
        for name, value in _overridden(problem, parameters or {}).items():
            model.parameters[name] = ca.DM(value)
        cols = model.columns("x")
        u, t = ca.SX.sym("u", model.m), ca.SX.sym("t")
        f = model.f(model.points(cols), u, t)
        # in place on its buffers: a fleet of 16 in-process rovers spent a fifth of its main
        # thread in fn(*args)'s DM round trips (16 calls a plant step)
        self._k = kernels.interpreted(
            ca.Function("plant_f", [*cols.values(), u, t], list(f.values()))
        )
        self._comps = list(problem.state)
        self._mans = [manifold(problem.state[c]) for c in self._comps]

    def __call__(self, x: dict[str, np.ndarray], u: np.ndarray, t: float) -> dict:
        k = self._k
        for buf, c, m in zip(k.inputs, self._comps, self._mans, strict=False):
            buf[:, 0] = m.to_data(x[c])
        k.inputs[-2][:, 0] = u
        k.inputs[-1][0, 0] = t
        k()
        return {c: o[:, 0].copy() for c, o in zip(self._comps, k.outputs, strict=True)}


class Plant:
    """The vehicle a controller drives: `state()` in wire form, `step(u, dt)` holds u for dt."""

    def __init__(
        self,
        problem: Problem,
        state: dict[str, list[float]] | None = None,
        *,
        substeps: int | None = None,
        rate_time_constant: float | None = None,
        wind: Sequence[float] | None = None,
        noise_std: float = 0.0,
        seed: int = 0,
        parameters: dict[str, object] | None = None,
    ) -> None:
        if rate_time_constant is not None and rate_time_constant <= 0:
            raise ValueError("rate_time_constant must be > 0 or None")
        if substeps is not None and substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.problem = problem
        self.parameters = dict(parameters or {})
        self.dynamics = ContinuousDynamics(problem, self.parameters)
        self.manifolds = {c: manifold(m) for c, m in problem.state.items()}
        for man in self.manifolds.values():  # its ⊞ runs every step: built before the first
            man.warm()
        self._brackets = {c: m.bracket for c, m in self.manifolds.items()}
        x0 = state if state is not None else problem.initial_state
        self.x = {c: m.codec.decode(x0[c]) for c, m in self.manifolds.items()}
        self.t = 0.0
        self.substeps = substeps
        self.tau = rate_time_constant
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng(seed)

        slices = problem.control_slices()
        lo, hi = problem.control_box()
        self.m = i = problem.control_dim
        self.u_min, self.u_max = np.array(lo, dtype=float), np.array(hi, dtype=float)
        self.steps = 0  # step() calls
        self.clipped = 0  # of them, commands outside the bounds (clipped, as an actuator does)
        lagged = rate_controls(problem) or list(problem.controls)
        self.lag_index = (
            np.concatenate([np.arange(i)[slices[n]] for n in lagged])
            if self.tau is not None
            else np.zeros(0, dtype=int)
        )
        rate_index = {j for n in rate_controls(problem) for j in np.arange(i)[slices[n]]}
        self._lag_zero = np.array([j in rate_index for j in self.lag_index], dtype=bool)
        self.lag: np.ndarray | None = None  # the lagged controls' actual values

        pos = problem.position
        self.position_component = pos
        self.velocity = problem.velocity_component(pos) if pos is not None else None
        self.wind: np.ndarray | None = None
        if wind is not None and np.any(np.asarray(wind, float) != 0.0):
            self.wind = self._disturbance(wind)
        if self.noise_std and self.velocity is None:
            raise ValueError("noise_std needs a model whose position's derivative is a state")

    def _disturbance(self, w: Sequence[float]) -> np.ndarray:
        if self.position_component is None:
            raise ValueError(
                f"wind/current needs a model with a position (model.position); "
                f"{self.problem.name} has none"
            )
        d = self.problem.position_dim
        a = np.asarray(w, dtype=float).ravel()
        if not np.all(np.isfinite(a)) or a.size < d or np.any(a[d:] != 0.0):
            raise ValueError(f"wind must be {d} finite numbers, got {list(w)!r}")
        return a[:d]

    def _drift(self, x: dict) -> np.ndarray:
        """The tangent of the position component that moves it at the world velocity `wind`."""
        c = self.position_component
        man, w = self.problem.state[c], self.wind  # type: ignore[index]
        if man == "SE2":
            th = float(x[c][2])  # type: ignore[index]
            cs, sn = math.cos(th), math.sin(th)
            return np.array([cs * w[0] + sn * w[1], -sn * w[0] + cs * w[1], 0.0])  # type: ignore[index]
        if man == "SE3":
            R = x[c][:3, :3]  # type: ignore[index]
            return np.concatenate([np.zeros(3), R.T @ w])  # gtsam order [w, v]
        return w  # type: ignore[return-value]

    # --------------------------------------------------------------------------- views
    def state(self) -> dict[str, list[float]]:
        return {c: m.codec.encode(self.x[c]) for c, m in self.manifolds.items()}

    def position(self) -> np.ndarray | None:
        """The position point (R2/R3, or a pose's translation), None for a model without one."""
        return position_of(self.problem, self.x)

    # --------------------------------------------------------------------------- motion
    def _f(self, x: dict, u: np.ndarray, t: float, accel: np.ndarray | None) -> dict:
        f = self.dynamics(x, u, t)
        if self.wind is not None and self.velocity is not None:
            air = dict(x)
            air[self.velocity] = x[self.velocity] - self.wind
            f[self.velocity] = self.dynamics(air, u, t)[self.velocity]
        elif self.wind is not None:
            c = self.position_component
            f[c] = f[c] + self._drift(x)  # type: ignore[index]
        if accel is not None:
            f[self.velocity] = f[self.velocity] + accel  # type: ignore[index]
        return f

    def step(self, u: Sequence[float] | np.ndarray, dt: float) -> None:
        """Advance dt seconds holding the command u (the controls stacked in the file's order)."""
        cmd = np.asarray(u, dtype=float).ravel()
        if cmd.shape != (self.m,) or not np.all(np.isfinite(cmd)):
            raise ValueError(f"u must be {self.m} finite numbers")
        if dt <= 0:
            raise ValueError("dt must be > 0")
        self.steps += 1
        clipped = np.clip(cmd, self.u_min, self.u_max)
        if np.any(np.abs(clipped - cmd) > CLIP_EPS):
            self.clipped += 1
        cmd = clipped
        n = self.substeps or DEFAULT_SUBSTEPS
        if self.tau is not None and self.substeps is None:
            n = max(n, math.ceil(4.0 * dt / self.tau))
        h = dt / n
        lagging = self.lag_index.size > 0
        if lagging and self.lag is None:
            self.lag = np.where(self._lag_zero, 0.0, cmd[self.lag_index])
        target = cmd[self.lag_index]

        def applied(a: np.ndarray | None) -> np.ndarray:
            if not lagging:
                return cmd
            v = cmd.copy()
            v[self.lag_index] = a
            return v

        # the lagged controls' first-order actuator is one more (Euclidean) part of the state
        # the RKMK step integrates (service/rkmk.py, the step the solver's model takes too)
        accel: np.ndarray | None = None

        def f(s: dict, tt: float) -> dict:
            out = self._f(s, applied(s.get(_LAG)), tt, accel)
            if lagging:
                out[_LAG] = (target - s[_LAG]) / self.tau
            return out

        def retract(s: dict, d: dict) -> dict:
            out = {c: m.retract(s[c], d[c]) for c, m in self.manifolds.items()}
            if lagging:
                out[_LAG] = s[_LAG] + d[_LAG]
            return out

        state, t = dict(self.x), self.t
        if lagging:
            state[_LAG] = self.lag
        for _ in range(n):
            if self.noise_std:  # held over the substep
                d = self.manifolds[self.velocity].dim  # type: ignore[index]
                accel = self._rng.normal(0.0, self.noise_std, d)
            state = rkmk.step(f, retract, self._brackets, state, t, h)
            t += h
        a = state.pop(_LAG, self.lag)
        x = state
        self.x, self.lag, self.t = x, a, t


def position_of(problem: Problem, x: dict[str, np.ndarray]) -> np.ndarray | None:
    """The position point of numeric state x: R<n> itself, SE2 x[:2], SE3 its translation."""
    pos = problem.position
    if pos is None:
        return None
    man, p = problem.state[pos], np.asarray(x[pos], dtype=float)
    if man == "SE2":
        return p[:2].copy()
    if man == "SE3":
        return p[:3, 3].copy()
    return p.copy()
