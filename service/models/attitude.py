"""Rigid-body attitude (a spacecraft): R in SO(3), body rate w, torque input, Euler's equations.

Discrete step: R1 = R0 Exp(w0 dt), w1 = w0 + dt J^-1 (tau - w0 x J w0). Residual rows [R, w].
On SO(3) a large-angle slew is one smooth path; Euler angles would meet gimbal lock at pitch 90°.
"""

from __future__ import annotations

import numpy as np

from schemas.problem import RigidBodyAttitudeModel
from service.manifolds import exp_so3, hat, log_so3, right_jacobian_inv


class RigidBodyAttitude:
    state = {"R": "SO3", "omega": "R3"}
    control_dim = 3

    def __init__(self, spec: RigidBodyAttitudeModel):
        self.spec = spec
        self.J = np.array(spec.inertia, float)
        self.Jinv = 1.0 / self.J

    def hover_control(self) -> np.ndarray:
        return np.zeros(3)

    def angular_accel(self, w: np.ndarray, tau: np.ndarray) -> np.ndarray:
        return self.Jinv * (tau - np.cross(w, self.J * w))

    def step(self, R: np.ndarray, w: np.ndarray, tau: np.ndarray, dt: float):
        return R @ exp_so3(w * dt), w + dt * self.angular_accel(w, tau)

    def dynamics_residual(
        self,
        R0: np.ndarray,
        w0: np.ndarray,
        tau: np.ndarray,
        R1: np.ndarray,
        w1: np.ndarray,
        dt: float,
        H: list | None,
    ) -> np.ndarray:
        """Jacobians, if H is given, for (R0, w0, tau, R1, w1)."""
        dR = R0.T @ R1
        theta = log_so3(dR)
        err = np.empty(6)
        err[0:3] = theta - w0 * dt
        err[3:6] = w1 - w0 - dt * self.angular_accel(w0, tau)
        if H is not None:
            Jri = right_jacobian_inv(theta)
            Jinv = np.diag(self.Jinv)
            dgyro = hat(w0) @ np.diag(self.J) - hat(self.J * w0)  # d(w x Jw)/dw
            JR0 = np.zeros((6, 3))
            JR0[0:3] = -Jri @ dR.T
            Jw0 = np.zeros((6, 3))
            Jw0[0:3] = -dt * np.eye(3)
            Jw0[3:6] = -np.eye(3) + dt * (Jinv @ dgyro)
            Jt = np.zeros((6, 3))
            Jt[3:6] = -dt * Jinv
            JR1 = np.zeros((6, 3))
            JR1[0:3] = Jri
            Jw1 = np.zeros((6, 3))
            Jw1[3:6] = np.eye(3)
            H[0], H[1], H[2], H[3], H[4] = JR0, Jw0, Jt, JR1, Jw1
        return err

    def residual_rows(self) -> dict[str, slice]:
        return {"R": slice(0, 3), "omega": slice(3, 6)}
