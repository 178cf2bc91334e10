"""Eq. (24): u = [w_x, w_y, w_z, T]; a_b = T/m e3 - D b / m with b the body velocity."""

from __future__ import annotations

import numpy as np

from schemas.problem import QuadrotorModel
from service.models.rigid_body import E3, RigidBodyModel


class Quadrotor(RigidBodyModel):
    control_dim = 4

    def __init__(self, spec: QuadrotorModel):
        super().__init__(spec.gravity, spec.mass)
        self.spec = spec
        self.drag = np.array(spec.drag, float)
        self._du = np.zeros((3, 4))
        self._du[2, 3] = 1.0 / spec.mass
        self._db = -np.diag(self.drag) / spec.mass

    def body_accel(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return (u[3] * E3 - self.drag * b) / self.mass

    def body_accel_n(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return (u[:, 3:4] * E3 - self.drag * b) / self.mass

    def body_accel_du(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self._du

    def body_accel_db(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self._db

    def hover_control(self) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, self.mass * self.g])
