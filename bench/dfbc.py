"""Differential-flatness-based controller (DFBC), the paper's baseline for figure-eight tracking.

As in Sun et al., "A comparative study of nonlinear MPC and differential-flatness-based control
for quadrotor agile flight" (paper ref. [31]): a PD law on position with the reference's
acceleration fed forward gives the desired thrust vector; the attitude that points the body z
axis along it (yaw held) is tracked by a proportional law on the SO(3) error, on top of the
reference's feed-forward body rates. Output: body rates and collective thrust, like graphmpc.
"""

from __future__ import annotations

import numpy as np

from schemas.problem import Problem
from service.reference import ReferenceTrajectory
from service.rotations import quat_to_matrix


def _vee(M: np.ndarray) -> np.ndarray:
    return np.array([M[2, 1], M[0, 2], M[1, 0]])


class Dfbc:
    def __init__(
        self,
        problem: Problem,
        kp: tuple[float, float, float] = (6.0, 6.0, 8.0),
        kv: tuple[float, float, float] = (4.0, 4.0, 5.0),
        kr: float = 8.0,
    ):
        if problem.model.type != "quadrotor":
            raise NotImplementedError("the DFBC baseline flies the quadrotor model only")
        self.problem = problem
        self.ref = ReferenceTrajectory.compiled(problem, 1, 2)  # its windows' kernels generated
        self.m = problem.model.mass
        self.g = problem.model.gravity
        self.drag = np.array(problem.model.drag, float)
        self.kp, self.kv, self.kr = np.array(kp), np.array(kv), kr
        self.lo, self.hi = np.array(problem.control_box(), dtype=float)

    def control(self, state: dict[str, list[float]], t: float) -> np.ndarray:
        R = quat_to_matrix(state["R"])
        p, v = np.asarray(state["p"], float), np.asarray(state["v"], float)
        dt = self.problem.horizon.dt
        kin = self.ref.kinematics(t)
        window = self.ref.window(t, dt, 2)
        omega_ff = self.ref.controls(window, dt)[0][:3]
        acc = kin.a - self.kp * (p - kin.p) - self.kv * (v - kin.v)
        # thrust vector: cancel gravity and the body-frame drag at the current velocity
        f = self.m * (acc + np.array([0.0, 0.0, self.g])) + R @ (self.drag * (R.T @ v))
        thrust = float(f @ R[:, 2])
        acc_des = f / self.m - np.array([0.0, 0.0, self.g])
        R_des = self.ref.flatness.attitudes(acc_des[None], self.ref.ref.yaw)[0]
        e_R = 0.5 * _vee(R_des.T @ R - R.T @ R_des)
        omega = R.T @ R_des @ omega_ff - self.kr * e_R
        return np.clip(np.concatenate([omega, [thrust]]), self.lo, self.hi)
