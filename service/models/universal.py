"""Eq. (9): the platform-agnostic model, u = [w, a] with a the body-frame specific force."""

from __future__ import annotations

import numpy as np

from schemas.problem import UniversalModel
from service.models.rigid_body import RigidBodyModel


class Universal(RigidBodyModel):
    control_dim = 6

    def __init__(self, spec: UniversalModel):
        super().__init__(spec.gravity, spec.mass)
        self.spec = spec
        self._du = np.zeros((3, 6))
        self._du[:, 3:6] = np.eye(3)
        self._db = np.zeros((3, 3))

    def body_accel(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return u[3:6]

    def body_accel_n(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return u[:, 3:6]

    def body_accel_du(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self._du

    def body_accel_db(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self._db

    def hover_control(self) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0, self.g])
