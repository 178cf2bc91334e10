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
from service.manifolds import manifold
from service.rotations import exp_so3, log_so3, log_so3_n, quat_to_matrix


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


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~10 µs on 3-vectors; this runs 2(N+1) times per solve
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def flat_attitude(acc: np.ndarray, yaw: float, g: float) -> np.ndarray:
    """Rotation whose body z is along acc + g e3 with the given heading."""
    f = acc + np.array([0.0, 0.0, g])
    zb = f / max(np.linalg.norm(f), 1e-6)
    xc = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    yb = _cross(zb, xc)
    yb /= max(np.linalg.norm(yb), 1e-9)
    xb = _cross(yb, zb)
    return np.column_stack([xb, yb, zb])


def flat_attitudes(acc: np.ndarray, yaw: float, g: float) -> np.ndarray:
    """flat_attitude for a stack of accelerations (n, 3) -> (n, 3, 3)."""
    f = acc + np.array([0.0, 0.0, g])
    zb = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-6)
    xc = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    yb = np.cross(zb, xc)
    yb /= np.maximum(np.linalg.norm(yb, axis=1, keepdims=True), 1e-9)
    xb = np.cross(yb, zb)
    return np.stack([xb, yb, zb], axis=2)


class ReferenceTrajectory:
    """Samples the reference at t, t+dt, ... and the matching control reference."""

    def __init__(self, problem: Problem):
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
        self.flat = self.kind in ("quadrotor", "universal")
        self._path = _padded(self.ref) if self.ref.type in TRANSLATION_REFERENCES else self.ref
        self.control_ref = (
            np.concatenate(
                [np.array(c.reference or [0.0] * c.dim, float) for c in problem.controls.values()]
            )
            if problem.controls
            else np.zeros(0)
        )

    def kinematics(self, t: float) -> Kinematics:
        return _translation(self._path, t)

    def window(self, t0: float, dt: float, count: int) -> list[dict[str, object]]:
        """`count` reference points from t0, per targeted component (numpy points)."""
        if isinstance(self.ref, AttitudeReference):
            return [self._attitude(t0 + k * dt, dt) for k in range(count)]
        if isinstance(self.ref, SetpointReference):
            state = self.problem.state
            pts = {c: manifold(state[c]).from_wire(v) for c, v in self.ref.state.items()}
            return [dict(pts) for _ in range(count)]
        ts = t0 + dt * np.arange(count)
        p, v, a = _translation_n(self._path, ts)
        if self.flat:
            # drag opposes velocity: the thrust axis also has to cancel it
            acc = a + self.drag * v / self.mass
            R = flat_attitudes(acc, self.ref.yaw, self.g)
            return [{"R": R[k], "p": p[k], "v": v[k]} for k in range(count)]
        heading = _headings(self.ref, v, t0 + dt * np.arange(count))
        out = []
        for k in range(count):
            out.append(self._targets(p[k, : self.d], v[k, : self.d], heading[k]))
        return out

    def context(self, t0: float, dt: float, count: int) -> np.ndarray:
        """Per step [t, ref.position, ref.velocity, ref.yaw] for the generic factors."""
        d = max(self.d, 1)
        out = np.zeros((2 * d + 2, count))
        out[0] = t0 + dt * np.arange(count)
        if self.ref.type in ("hover", "line", "circle", "figure_eight", "waypoints") and self.d:
            p, v, _ = _translation_n(self._path, out[0])
            out[1 : 1 + d] = p[:, :d].T
            out[1 + d : 1 + 2 * d] = v[:, :d].T
            out[1 + 2 * d] = _headings(self.ref, v, out[0])
        return out

    def _targets(self, p: np.ndarray, v: np.ndarray, heading: float) -> dict[str, object]:
        out: dict[str, object] = {}
        c, s = math.cos(heading), math.sin(heading)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        for comp, man in self.problem.state.items():
            if comp not in self.targets:
                continue
            if comp == self.position:
                if man == "SE2":
                    out[comp] = np.array([p[0], p[1], heading])
                elif man == "SE3":
                    X = np.eye(4)
                    X[:3, :3], X[:3, 3] = Rz, p
                    out[comp] = X
                else:
                    out[comp] = p.copy()
            elif comp == self.velocity:
                out[comp] = v.copy()
            elif man == "SO2":
                out[comp] = np.array([heading])
            elif man == "SO3":
                out[comp] = Rz
        return out

    def controls(self, states: list[dict[str, object]], dt: float) -> list[np.ndarray]:
        """Feed-forward control per step: the presets' from the reference (body rates, thrust,
        torque); any other model's from its controls' `reference` (default zero)."""
        if self.flat:
            return self._translation_controls(states, dt)
        if self.kind == "rigid_body_attitude" and isinstance(self.ref, AttitudeReference):
            out = []
            J = np.array(self.problem.model.inertia)
            for k in range(len(states) - 1):
                Ra, Rb = states[k]["R"], states[k + 1]["R"]
                omega = log_so3(Ra.T @ Rb) / dt  # type: ignore[union-attr]
                out.append(np.cross(omega, J * omega))
            return out
        return [self.control_ref.copy() for _ in range(len(states) - 1)]

    def _translation_controls(self, states: list[dict], dt: float) -> list[np.ndarray]:
        R = np.array([s["R"] for s in states])
        v = np.array([s["v"] for s in states])
        omega = log_so3_n(np.einsum("nji,njk->nik", R[:-1], R[1:])) / dt
        acc = (v[1:] - v[:-1]) / dt + self.drag * v[:-1] / self.mass
        acc[:, 2] += self.g
        if self.kind == "quadrotor":
            thrust = self.mass * np.einsum("ni,ni->n", acc, R[:-1, :, 2])
            u = np.concatenate([omega, thrust[:, None]], axis=1)
        else:
            u = np.concatenate([omega, np.einsum("nji,nj->ni", R[:-1], acc)], axis=1)
        return list(u)

    def _attitude(self, t: float, dt: float) -> dict[str, object]:
        kf = self.ref.keyframes  # type: ignore[union-attr]
        rot = next(c for c, m in self.problem.state.items() if m == "SO3")
        rate = self.problem.velocity_component(rot)
        if t <= kf[0].t or len(kf) == 1:
            R, w = quat_to_matrix(kf[0].q if t <= kf[0].t else kf[-1].q), np.zeros(3)
        else:
            R, w = quat_to_matrix(kf[-1].q), np.zeros(3)
            for a, b in zip(kf, kf[1:], strict=False):
                if t <= b.t:
                    Ra, Rb = quat_to_matrix(a.q), quat_to_matrix(b.q)
                    w = log_so3(Ra.T @ Rb) / (b.t - a.t)
                    R = Ra @ exp_so3(w * (t - a.t))
                    break
        out: dict[str, object] = {rot: R}
        if rate is not None:
            out[rate] = w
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


def _headings(ref: object, v: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Path tangent angle per step; where the path stands still, the heading it last moved
    along (before it starts: the one it will start along; a hover: its `yaw`)."""
    out = np.empty(v.shape[0])
    for k in range(v.shape[0]):
        if math.hypot(v[k, 0], v[k, 1]) > 1e-6:
            out[k] = math.atan2(v[k, 1], v[k, 0])
        else:
            out[k] = _resting_heading(ref, float(times[k]))
    return out


def _resting_heading(ref: object, t: float) -> float:
    legs: list[tuple[float, list[float], list[float]]] = []
    if isinstance(ref, LineReference):
        legs = [(0.0, ref.start, ref.end)]
    elif isinstance(ref, WaypointsReference):
        legs = [
            (a.t, a.position, b.position) for a, b in zip(ref.points, ref.points[1:], strict=False)
        ]
    moving = [
        (t0, b[0] - a[0], b[1] - a[1])
        for t0, a, b in legs
        if math.hypot(b[0] - a[0], b[1] - a[1]) > 1e-9
    ]
    if not moving:
        return float(getattr(ref, "yaw", 0.0))
    past = [m for m in moving if m[0] <= t]
    _, dx, dy = past[-1] if past else moving[0]
    return math.atan2(dy, dx)
