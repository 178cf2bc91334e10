"""The translational rigid-body family on SO(3) x R3 x R3: eq. (9) and its quadrotor case (24).

Both share the kinematics p' = v, R' = R [w]x, v' = -g e3 + R a_b(u, R^T v); a model differs only
in the body-frame specific force a_b and which control elements are the body rates. The dynamics
residual is eq. (10), generalised so that a_b may depend on the body velocity (drag).
Residual rows are ordered [p, R, v] as in the paper.
"""

from __future__ import annotations

import numpy as np

from service.manifolds import exp_so3, hat, log_so3, right_jacobian_inv

E3 = np.array([0.0, 0.0, 1.0])


class RigidBodyModel:
    """Base for models whose state is R (SO3), p (R3), v (R3) and whose u starts with w."""

    state = {"R": "SO3", "p": "R3", "v": "R3"}
    control_dim = 6

    def __init__(self, gravity: float, mass: float):
        self.g = gravity
        self.mass = mass
        self.ge3 = np.array([0.0, 0.0, gravity])

    # --- the part a concrete model supplies ------------------------------------------------
    def body_accel(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Specific force in the body frame for control u and body velocity b = R^T v."""
        raise NotImplementedError

    def body_accel_du(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def body_accel_db(self, u: np.ndarray, b: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def hover_control(self) -> np.ndarray:
        raise NotImplementedError

    # --- shared ----------------------------------------------------------------------------
    def accel_world(
        self, R: np.ndarray, v: np.ndarray, u: np.ndarray, H: list | None = None
    ) -> np.ndarray:
        """a_w = -g e3 + R a_b(u, R^T v); H gets [d/dR (right), d/dv, d/du] when given."""
        b = R.T @ v
        ab = self.body_accel(u, b)
        if H is not None:
            Aa = self.body_accel_db(u, b)
            H.append(-R @ hat(ab) + R @ Aa @ hat(b))
            H.append(R @ Aa @ R.T)
            H.append(R @ self.body_accel_du(u, b))
        return R @ ab - self.ge3

    def step(
        self, R: np.ndarray, p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The discrete step that makes the eq. (10) residual zero (used for warm starts)."""
        a = self.body_accel(u, R.T @ v)
        p1 = p + v * dt - 0.5 * self.ge3 * dt * dt + R @ a * (0.5 * dt * dt)
        v1 = v - self.ge3 * dt + R @ a * dt
        return R @ exp_so3(u[:3] * dt), p1, v1

    def dynamics_residual(
        self,
        R0: np.ndarray,
        p0: np.ndarray,
        v0: np.ndarray,
        u: np.ndarray,
        R1: np.ndarray,
        p1: np.ndarray,
        v1: np.ndarray,
        dt: float,
        H: list | None,
    ) -> np.ndarray:
        """Eq. (10); H, if given, is filled with the Jacobians for (R0, p0, v0, u, R1, p1, v1)."""
        Rt = R0.T
        b = Rt @ v0
        a = self.body_accel(u, b)
        half_dt2 = 0.5 * dt * dt
        dp = Rt @ (p1 - p0 - v0 * dt + self.ge3 * half_dt2)
        dv = Rt @ (v1 - v0 + self.ge3 * dt)
        dR = Rt @ R1
        theta = log_so3(dR)
        err = np.empty(9)
        err[0:3] = dp - half_dt2 * a
        err[3:6] = theta - u[:3] * dt
        err[6:9] = dv - dt * a
        if H is not None:
            m = u.shape[0]
            Aa = self.body_accel_db(u, b)
            Au = self.body_accel_du(u, b)
            Hb = hat(b)
            Jri = right_jacobian_inv(theta)
            JR0 = np.zeros((9, 3))
            JR0[0:3] = hat(dp) - half_dt2 * (Aa @ Hb)
            JR0[3:6] = -Jri @ dR.T
            JR0[6:9] = hat(dv) - dt * (Aa @ Hb)
            Jp0 = np.zeros((9, 3))
            Jp0[0:3] = -Rt
            Jv0 = np.zeros((9, 3))
            Jv0[0:3] = -dt * Rt - half_dt2 * (Aa @ Rt)
            Jv0[6:9] = -Rt - dt * (Aa @ Rt)
            Ju = np.zeros((9, m))
            Ju[0:3] = -half_dt2 * Au
            Ju[3:6, 0:3] = -dt * np.eye(3)
            Ju[6:9] = -dt * Au
            JR1 = np.zeros((9, 3))
            JR1[3:6] = Jri
            Jp1 = np.zeros((9, 3))
            Jp1[0:3] = Rt
            Jv1 = np.zeros((9, 3))
            Jv1[6:9] = Rt
            H[0], H[1], H[2], H[3], H[4], H[5], H[6] = JR0, Jp0, Jv0, Ju, JR1, Jp1, Jv1
        return err

    def paper_covariance(self, dt: float, sigma_acc: float, sigma_omega: float, reg: float):
        """Eq. (11) for residual rows [p, R, v], plus `reg` of its diagonal (it is singular)."""
        sa2, sw2 = sigma_acc**2, sigma_omega**2
        P = np.zeros((9, 9))
        eye = np.eye(3)
        P[0:3, 0:3] = 0.25 * dt * dt * sa2 * eye
        P[0:3, 6:9] = P[6:9, 0:3] = 0.5 * dt * sa2 * eye
        P[3:6, 3:6] = sw2 * eye
        P[6:9, 6:9] = sa2 * eye
        P *= dt * dt
        return P + reg * np.diag(np.diag(P))

    def residual_rows(self) -> dict[str, slice]:
        return {"p": slice(0, 3), "R": slice(3, 6), "v": slice(6, 9)}
