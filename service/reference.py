"""Reference trajectories: the problem's `reference` sampled over the horizon window.

For translation references the attitude and thrust references come from differential flatness
(thrust axis along a + g e3, yaw held), so the reference factor pulls the attitude the way the
vehicle must tilt to follow the path rather than toward level.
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
    WaypointsReference,
)
from service.manifolds import exp_so3, log_so3, quat_to_matrix


@dataclass
class Kinematics:
    """Position, velocity and acceleration at one time (ENU)."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray


def _translation(ref: object, t: float) -> Kinematics:
    z3 = np.zeros(3)
    if isinstance(ref, HoverReference):
        return Kinematics(np.array(ref.position, float), z3, z3.copy())
    if isinstance(ref, CircleReference):
        sgn = -1.0 if ref.clockwise else 1.0
        w = sgn * ref.speed / ref.radius
        th = w * t
        c, s = math.cos(th), math.sin(th)
        cx, cy = ref.center
        r = ref.radius
        return Kinematics(
            np.array([cx + r * c, cy + r * s, ref.height]),
            np.array([-r * w * s, r * w * c, 0.0]),
            np.array([-r * w * w * c, -r * w * w * s, 0.0]),
        )
    if isinstance(ref, FigureEightReference):
        a, b = ref.size
        w = 2.0 * math.pi / ref.period
        cx, cy = ref.center
        return Kinematics(
            np.array([cx + a * math.sin(w * t), cy + 0.5 * b * math.sin(2 * w * t), ref.height]),
            np.array([a * w * math.cos(w * t), b * w * math.cos(2 * w * t), 0.0]),
            np.array([-a * w * w * math.sin(w * t), -2 * b * w * w * math.sin(2 * w * t), 0.0]),
        )
    if isinstance(ref, LineReference):
        p0, p1 = np.array(ref.start, float), np.array(ref.end, float)
        length = float(np.linalg.norm(p1 - p0))
        if length < 1e-9:
            return Kinematics(p0, z3, z3.copy())
        u = (p1 - p0) / length
        s = ref.speed * t
        if s >= length:
            return Kinematics(p1, z3, z3.copy())
        return Kinematics(p0 + s * u, ref.speed * u, z3.copy())
    if isinstance(ref, WaypointsReference):
        pts = ref.points
        if t <= pts[0].t:
            return Kinematics(np.array(pts[0].position, float), z3, z3.copy())
        for a_, b_ in zip(pts, pts[1:], strict=False):
            if t <= b_.t:
                pa, pb = np.array(a_.position, float), np.array(b_.position, float)
                vel = (pb - pa) / (b_.t - a_.t)
                return Kinematics(pa + vel * (t - a_.t), vel, z3.copy())
        return Kinematics(np.array(pts[-1].position, float), z3, z3.copy())
    raise TypeError(f"not a translation reference: {type(ref).__name__}")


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
        self.kind = problem.model.type
        self.g = getattr(problem.model, "gravity", 9.81)
        self.mass = getattr(problem.model, "mass", 1.0)
        drag = getattr(problem.model, "drag", [0.0, 0.0, 0.0])
        self.drag = np.array(drag, float)

    def kinematics(self, t: float) -> Kinematics:
        return _translation(self.ref, t)

    def window(self, t0: float, dt: float, count: int) -> list[dict[str, object]]:
        """`count` reference states from t0: R as 3x3 matrix, vectors as numpy arrays."""
        if isinstance(self.ref, AttitudeReference):
            return [self._attitude(t0 + k * dt, dt) for k in range(count)]
        kins = [self.kinematics(t0 + k * dt) for k in range(count)]
        p = np.array([k.p for k in kins])
        v = np.array([k.v for k in kins])
        # drag opposes velocity: the thrust axis also has to cancel it
        acc = np.array([k.a for k in kins]) + self.drag * v / self.mass
        R = flat_attitudes(acc, self.ref.yaw, self.g)
        return [{"R": R[k], "p": p[k], "v": v[k]} for k in range(count)]

    def controls(self, states: list[dict[str, object]], dt: float) -> list[np.ndarray]:
        """Feed-forward control per step: body rates from the attitude reference, thrust."""
        if self.kind != "rigid_body_attitude":
            return self._translation_controls(states, dt)
        out = []
        for k in range(len(states) - 1):
            Ra, Rb = states[k]["R"], states[k + 1]["R"]
            omega = log_so3(Ra.T @ Rb) / dt  # type: ignore[union-attr]
            if self.kind == "rigid_body_attitude":
                J = np.array(self.problem.model.inertia)
                out.append(np.cross(omega, J * omega))
                continue
            vk = np.asarray(states[k]["v"])
            vn = np.asarray(states[k + 1]["v"])
            acc = (vn - vk) / dt + self.drag * vk / self.mass + np.array([0.0, 0.0, self.g])
            if self.kind == "quadrotor":
                thrust = self.mass * float(acc @ Ra[:, 2])  # type: ignore[index]
                out.append(np.concatenate([omega, [thrust]]))
            else:
                out.append(np.concatenate([omega, Ra.T @ acc]))  # type: ignore[union-attr]
        return out

    def _translation_controls(self, states: list[dict], dt: float) -> list[np.ndarray]:
        from service.batch import log_so3_n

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
        if t <= kf[0].t or len(kf) == 1:
            R = quat_to_matrix(kf[0].q if t <= kf[0].t else kf[-1].q)
            return {"R": R, "omega": np.zeros(3)}
        for a, b in zip(kf, kf[1:], strict=False):
            if t <= b.t:
                Ra, Rb = quat_to_matrix(a.q), quat_to_matrix(b.q)
                rate = log_so3(Ra.T @ Rb) / (b.t - a.t)
                return {"R": Ra @ exp_so3(rate * (t - a.t)), "omega": rate}
        return {"R": quat_to_matrix(kf[-1].q), "omega": np.zeros(3)}
