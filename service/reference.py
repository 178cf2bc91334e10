"""Reference trajectories: the problem's `reference` sampled over the horizon window.

A path gives position, velocity and heading (its tangent). For the multirotor presets the
attitude and thrust references come from differential flatness (thrust axis along a + g e3, yaw
held), so the reference factor pulls the attitude the way the vehicle must tilt to follow the
path rather than toward level; any other model's SO2/SO3/SE2/SE3 components get the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.problem import (
    AttitudeReference,
    CircleReference,
    FigureEightReference,
    HoverReference,
    LineReference,
    Problem,
    SetpointReference,
    WaypointsReference,
)
from schemas.reference import TRANSLATION_REFERENCES
from service.compiler import flatness
from service.manifolds import exp_so3_n, log_so3, log_so3_n, manifold
from service.rotations import quat_to_matrix


@dataclass
class Kinematics:
    """Position, velocity and acceleration at one time (ENU)."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray


def _translation(ref: object, t: float) -> Kinematics:
    p, v, a = _translation_n(ref, np.array([t]))
    return Kinematics(p[0], v[0], a[0])


def _translation_n(ref: object, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration (n, 3) of a path at the times `ts` (ENU)."""
    n = ts.shape[0]
    p, v, a = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    if isinstance(ref, HoverReference):
        p[:] = ref.position
    elif isinstance(ref, CircleReference):
        w = (-1.0 if ref.clockwise else 1.0) * ref.speed / ref.radius
        c, s, r = np.cos(w * ts), np.sin(w * ts), ref.radius
        p[:, 0], p[:, 1], p[:, 2] = ref.center[0] + r * c, ref.center[1] + r * s, ref.height
        v[:, 0], v[:, 1] = -r * w * s, r * w * c
        a[:, 0], a[:, 1] = -r * w * w * c, -r * w * w * s
    elif isinstance(ref, FigureEightReference):
        A, B = ref.size
        w = 2.0 * math.pi / ref.period
        s1, c1, s2, c2 = np.sin(w * ts), np.cos(w * ts), np.sin(2 * w * ts), np.cos(2 * w * ts)
        p[:, 0], p[:, 1], p[:, 2] = ref.center[0] + A * s1, ref.center[1] + 0.5 * B * s2, ref.height
        v[:, 0], v[:, 1] = A * w * c1, B * w * c2
        a[:, 0], a[:, 1] = -A * w * w * s1, -2 * B * w * w * s2
    elif isinstance(ref, LineReference | WaypointsReference):
        if isinstance(ref, LineReference):
            p0, p1 = np.array(ref.start, float), np.array(ref.end, float)
            length = float(np.linalg.norm(p1 - p0))
            times = np.array([0.0, length / ref.speed])
            points = np.stack([p0, p1])
        else:
            times = np.array([w.t for w in ref.points])
            points = np.array([w.position for w in ref.points], dtype=float)
        # piecewise linear in time, holding the ends: interpolate, and the leg's velocity
        for i in range(3):
            p[:, i] = np.interp(ts, times, points[:, i])
        if times.size > 1:
            leg = np.clip(np.searchsorted(times, ts, side="left") - 1, 0, times.size - 2)
            if isinstance(ref, LineReference):  # moving from the start, stopped at the end
                inside = (ts >= times[0]) & (ts < times[-1])
            else:  # waypoints: each leg owns its end time
                inside = (ts > times[0]) & (ts <= times[-1])
            vel = (points[1:] - points[:-1]) / np.maximum(np.diff(times), 1e-12)[:, None]
            v[inside] = vel[leg[inside]]
    else:
        raise TypeError(f"not a translation reference: {type(ref).__name__}")
    return p, v, a


class FlatWindow:
    """Differential flatness (service/compiler/flatness.py) over stacked points: windows of a
    length kernels were generated for through them (a solver's library's, `attach`, or a
    library of their own, `build`, for a reference no solver owns: the baselines'), any other
    through CasADi's virtual machine (lint, tracking errors: nothing timed)."""

    def __init__(self, kind: str, g: float, mass: float, drag: np.ndarray) -> None:
        self.kind = kind
        self.g, self.mass, self.drag = g, mass, drag
        self._kernels: dict[int, tuple] = {}  # window length -> (attitudes, feed-forward)

    def build(self, count: int) -> None:
        """Kernels of their own for windows of `count` points (cached like any kernel)."""
        from service.compiler import kernels

        lib = kernels.build(flatness.window_functions(count, self.kind, "gm"))
        self.attach(lib["gm_flat_attitude"], lib.kernels.get("gm_flat_feedforward"))

    def attach(self, attitude, feedforward) -> None:  # noqa: ANN001 - compiler.kernels.Kernel
        """Evaluate windows of these kernels' length with them (Program.flat); `feedforward`
        None for one-point windows (nothing between them)."""
        attitude.inputs[2][...] = self.g
        if feedforward is not None:
            feedforward.inputs[3][...] = self.g
            feedforward.inputs[4][:, 0] = self.drag
            feedforward.inputs[5][...] = self.mass
        self._kernels[attitude.inputs[0].shape[1]] = (attitude, feedforward)

    def attitudes(self, acc: np.ndarray, yaw: float) -> np.ndarray:
        """(n, 3) accelerations (drag included) -> (n, 3, 3) attitudes."""
        n = acc.shape[0]
        kernels = self._kernels.get(n)
        if kernels is not None:
            k = kernels[0]
            k.inputs[0][...] = acc.T
            k.inputs[1][...] = yaw
            k()
            data = k.outputs[0]
        else:
            fn = flatness.numeric_attitudes(n)
            data = np.asarray(fn(acc.T, yaw, self.g))
        # SO3's data is each matrix column by column: back to (n, 3, 3), a copy of its own
        return data.T.reshape(n, 3, 3).transpose(0, 2, 1).copy()

    def feedforward(self, R: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """(n, 3, 3) attitudes and (n, 3) velocities -> the (n - 1) x m controls between them."""
        n = R.shape[0]
        if n < 2:
            return np.zeros((0, flatness.control_size(self.kind)))
        data = R.transpose(0, 2, 1).reshape(n, 9).T
        kernels = self._kernels.get(n)
        if kernels is not None and kernels[1] is not None:
            k = kernels[1]
            k.inputs[0][...] = data
            k.inputs[1][...] = v.T
            k.inputs[2][...] = dt
            k()
            U, near = k.outputs[0].T.copy(), k.outputs[1]
        else:
            fn = flatness.numeric_feedforward(n, self.kind)
            U, near = fn(data, v.T, dt, self.g, self.drag, self.mass)
            U, near = np.asarray(U).T.copy(), np.asarray(near)
        hard = np.flatnonzero(near[0] > 0)
        if hard.size:  # near pi the closed-form Log loses its axis: those steps numerically
            U[hard, :3] = log_so3_n(np.einsum("nji,njk->nik", R[hard], R[hard + 1])) / dt
        return U


class ReferenceTrajectory:
    """Samples the reference at t, t+dt, ... and the matching control reference. `flat`: the
    kernels a solver's library holds for its windows' flatness (Program.flat); a reference
    without them that is ticked (a baseline's) builds its own (`compiled`)."""

    def __init__(self, problem: Problem, flat: tuple | None = None):
        self.problem = problem
        self.ref = problem.reference
        self.kind = problem.preset
        model = problem.model
        self.g = getattr(model, "gravity", 9.81)
        self.mass = getattr(model, "mass", 1.0)
        self.drag = np.array(getattr(model, "drag", [0.0, 0.0, 0.0]), float)
        self.d = problem.position_dim
        self.position = problem.position
        self.velocity = problem.velocity_component(problem.position) if problem.position else None
        self.targets = problem._reference_targets()
        self.flat = flatness.flat(problem)
        self.flatness = FlatWindow(self.kind, self.g, self.mass, self.drag)
        if flat is not None:  # a solve's window (N + 1 points) in the solver's kernels
            self.flatness.attach(*flat)
        self._path = _padded(self.ref) if self.ref.type in TRANSLATION_REFERENCES else self.ref
        self.control_ref = (
            np.concatenate(
                [np.array(c.reference or [0.0] * c.dim, float) for c in problem.controls.values()]
            )
            if problem.controls
            else np.zeros(0)
        )
        self._resting = _resting_legs(self.ref)
        if isinstance(self.ref, AttitudeReference):  # keyframes' rotations and segment rates
            kf = self.ref.keyframes
            kf_R = [quat_to_matrix(k.q) for k in kf]
            rates = [
                log_so3(Ra.T @ Rb) / (b.t - a.t)
                for Ra, Rb, a, b in zip(kf_R, kf_R[1:], kf, kf[1:], strict=False)
            ]
            times = np.array([k.t for k in kf], float)
            self._keyframes = (times, np.array(kf_R), np.array(rates).reshape(-1, 3))
            self._rot = next(c for c, m in problem.state.items() if m == "SO3")
            self._rate = problem.velocity_component(self._rot)
        self._last_path: tuple | None = None
        self._setpoint: dict[str, np.ndarray] = {}
        if isinstance(self.ref, SetpointReference):
            state = problem.state
            self._setpoint = {
                c: manifold(state[c]).codec.decode(v) for c, v in self.ref.state.items()
            }

    @classmethod
    def compiled(cls, problem: Problem, *counts: int) -> ReferenceTrajectory:
        """A reference whose flatness (a flat preset's) runs generated kernels for windows of
        N + 1 points and of `counts`, as a solver's does: for the baselines, whose ticks are
        timed beside graphmpc's."""
        ref = cls(problem)
        if ref.flat:
            for count in {problem.horizon.steps + 1, *counts}:
                ref.flatness.build(count)
        return ref

    def kinematics(self, t: float) -> Kinematics:
        return _translation(self._path, t)

    def window(self, t0: float, dt: float, count: int) -> list[dict[str, object]]:
        """`count` reference points from t0, per targeted component (numpy points)."""
        return rows(self.window_arrays(t0, dt, count), count)

    def window_arrays(self, t0: float, dt: float, count: int) -> dict[str, np.ndarray]:
        """`window` as one stack of points per targeted component (count x point shape): the
        solver's per-tick form, no per-step Python."""
        if isinstance(self.ref, AttitudeReference):
            return self._attitude_window(t0 + dt * np.arange(count))
        if isinstance(self.ref, SetpointReference):
            return {c: np.repeat(x[None], count, axis=0) for c, x in self._setpoint.items()}
        ts = t0 + dt * np.arange(count)
        p, v, a = _translation_n(self._path, ts)
        # a solve asks `context` for this same window next (set_times): it is kept for that
        # one call (consumed there, so nothing a caller later does to these arrays leaks)
        self._last_path = ((t0, dt, count), (p, v, None))
        if self.flat:
            # drag opposes velocity: the thrust axis also has to cancel it
            acc = a + self.drag * v / self.mass
            return {"R": self.flatness.attitudes(acc, self.ref.yaw), "p": p, "v": v}
        heading = self._headings(ts, v)
        self._last_path = ((t0, dt, count), (p, v, heading))
        return self._targets(p[:, : self.d], v[:, : self.d], heading)

    def context(self, t0: float, dt: float, count: int) -> dict[str, np.ndarray]:
        """Per step the reference context the generic factors read, by their parameter slots'
        names (service/compiler/params.py): "context.t" (count), "context.position" and
        "context.velocity" (d x count, d >= 1), "context.yaw" (count)."""
        d = max(self.d, 1)
        ts = t0 + dt * np.arange(count)
        out = {
            "context.t": ts,
            "context.position": np.zeros((d, count)),
            "context.velocity": np.zeros((d, count)),
            "context.yaw": np.zeros(count),
        }
        if self.ref.type in TRANSLATION_REFERENCES and self.d:
            last, self._last_path = self._last_path, None
            if last is not None and last[0] == (t0, dt, count):
                p, v, heading = last[1]
            else:
                (p, v, _), heading = _translation_n(self._path, ts), None
            out["context.position"][...] = p[:, :d].T
            out["context.velocity"][...] = v[:, :d].T
            out["context.yaw"][...] = self._headings(ts, v) if heading is None else heading
        return out

    def _headings(self, ts: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Path tangent angle per step; where the path stands still, the heading it last moved
        along (before it starts: the one it will start along; a hover: its `yaw`)."""
        moving = np.hypot(v[:, 0], v[:, 1]) > 1e-6
        # math.atan2, not np.arctan2: numpy's SIMD one differs in the last bit in ~8 % of cases
        out = np.array(
            [math.atan2(y, x) for x, y in zip(v[:, 0].tolist(), v[:, 1].tolist(), strict=True)]
        )
        if not moving.all():
            t0s, angles = self._resting
            if t0s.size == 0:
                out[~moving] = float(getattr(self.ref, "yaw", 0.0))
            else:  # the last moving leg begun by then, else the first
                leg = np.maximum(np.searchsorted(t0s, ts[~moving], side="right") - 1, 0)
                out[~moving] = angles[leg]
        return out

    def _targets(self, p: np.ndarray, v: np.ndarray, heading: np.ndarray) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        n = heading.shape[0]
        c, s = np.cos(heading), np.sin(heading)
        Rz = np.zeros((n, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        for comp, man in self.problem.state.items():
            if comp not in self.targets:
                continue
            if comp == self.position:
                if man == "SE2":
                    out[comp] = np.column_stack([p[:, 0], p[:, 1], heading])
                elif man == "SE3":
                    X = np.zeros((n, 4, 4))
                    X[:, :3, :3], X[:, :3, 3], X[:, 3, 3] = Rz, p, 1.0
                    out[comp] = X
                else:
                    out[comp] = p.copy()
            elif comp == self.velocity:
                out[comp] = v.copy()
            elif man == "SO2":
                out[comp] = heading[:, None].copy()
            elif man == "SO3":
                out[comp] = Rz
        return out

    def controls(self, states: list[dict[str, object]], dt: float) -> list[np.ndarray]:
        """Feed-forward control per step: the presets' from the reference (body rates, thrust,
        torque); any other model's from its controls' `reference` (default zero)."""
        return list(self.controls_array(stack(states), len(states), dt))

    def controls_array(self, states: dict[str, np.ndarray], count: int, dt: float) -> np.ndarray:
        """`controls` from `window_arrays`' stacks: (count - 1) x m."""
        if self.flat:
            return self.flatness.feedforward(states["R"], states["v"], dt)
        if self.kind == "rigid_body_attitude" and isinstance(self.ref, AttitudeReference):
            R = states[next(c for c, m in self.problem.state.items() if m == "SO3")]
            omega = log_so3_n(np.einsum("nji,njk->nik", R[:-1], R[1:])) / dt
            return np.cross(omega, np.array(self.problem.model.inertia) * omega)
        return np.repeat(self.control_ref[None], count - 1, axis=0)

    def _attitude_window(self, ts: np.ndarray) -> dict[str, np.ndarray]:
        """Keyframes slerped at constant rate: the rotation and its body rate at each time
        (held at the first before it, at the last after it)."""
        kf_t, kf_R, rates = self._keyframes
        # a time's segment is the first whose end it does not pass; past the last, the last
        # keyframe held (rate 0: Exp(0) = I exactly), before the first, the first held
        seg = np.searchsorted(kf_t[1:], ts, side="left")
        held = seg == rates.shape[0]
        seg = np.minimum(seg, rates.shape[0] - 1) if rates.shape[0] else seg
        before = ts <= kf_t[0]
        if rates.shape[0]:
            w = np.where((held | before)[:, None], 0.0, rates[seg])
            start = np.where(held, kf_t.size - 1, seg)
        else:
            w, start = np.zeros((ts.shape[0], 3)), np.zeros(ts.shape[0], int)
        start = np.where(before, 0, start)
        R = kf_R[start] @ exp_so3_n(w * (ts - kf_t[start])[:, None])
        out = {self._rot: R}
        if self._rate is not None:
            out[self._rate] = w
        return out


def _padded(ref: object) -> object:
    """A 2-D path's points padded to 3-D, so one kinematics function serves both."""
    fields = {"position", "start", "end"}
    if not any(len(getattr(ref, f, [0, 0, 0])) == 2 for f in fields) and not isinstance(
        ref, WaypointsReference
    ):
        return ref
    data = ref.model_dump()  # type: ignore[attr-defined]
    for f in fields & set(data):
        data[f] = list(data[f]) + [0.0] * (3 - len(data[f]))
    for pt in data.get("points", []):
        pt["position"] = list(pt["position"]) + [0.0] * (3 - len(pt["position"]))
    return type(ref).model_validate(data)  # type: ignore[attr-defined]


def _resting_legs(ref: object) -> tuple[np.ndarray, np.ndarray]:
    """The start time and heading of each leg of a line or waypoints path that moves in xy,
    in time order (what a stopped path's heading falls back on; none: the `yaw`)."""
    legs: list[tuple[float, list[float], list[float]]] = []
    if isinstance(ref, LineReference):
        legs = [(0.0, ref.start, ref.end)]
    elif isinstance(ref, WaypointsReference):
        legs = [
            (a.t, a.position, b.position) for a, b in zip(ref.points, ref.points[1:], strict=False)
        ]
    moving = [
        (t0, math.atan2(b[1] - a[1], b[0] - a[0]))
        for t0, a, b in legs
        if math.hypot(b[0] - a[0], b[1] - a[1]) > 1e-9
    ]
    return np.array([m[0] for m in moving], float), np.array([m[1] for m in moving], float)


def rows(arrays: dict[str, np.ndarray], count: int) -> list[dict[str, object]]:
    """Stacked points per component -> one dict of points per step."""
    return [{c: a[k] for c, a in arrays.items()} for k in range(count)]


def stack(states: list[dict]) -> dict[str, np.ndarray]:
    """One dict of points per step -> stacked points per component."""
    if not states:
        return {}
    return {c: np.array([s[c] for s in states], dtype=float) for c in states[0]}
