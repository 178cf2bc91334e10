"""Numerical plants: the "real" vehicle the MPC controls in the simulator and the tests.

They integrate the same equations the solver's models discretise, but with RK4 at a finer step,
an optional first-order body-rate loop (the vehicle's inner loop), wind and process noise, so a
closed loop shows model mismatch the way a real vehicle would.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from schemas.problem import Problem, QuadrotorModel, RigidBodyAttitudeModel, UniversalModel
from service.rotations import hat, matrix_to_quat, orthonormalize, quat_normalize, quat_to_matrix


def _vec3(x: Sequence[float] | np.ndarray | None, name: str) -> np.ndarray:
    a = np.zeros(3) if x is None else np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return a


def _rotation(R: Sequence[float] | np.ndarray | None) -> np.ndarray:
    if R is None:
        return np.eye(3)
    a = np.asarray(R, dtype=float)
    if a.shape == (4,):
        return quat_to_matrix(quat_normalize(a))  # ValueError for a zero quaternion
    if a.shape == (3, 3):
        return orthonormalize(a)
    raise ValueError("R must be a 3x3 matrix or a quaternion [w, x, y, z]")


class RigidBodyPlant:
    """R, p, v (world ENU) and omega (body FLU) driven by body rates and a body specific force.

    p' = v, R' = R [omega]x, v' = -g e3 + R a_body - R D R^T (v - wind) / m (+ noise).
    With rate_time_constant None the body rate follows the command exactly (the solver's
    kinematic assumption); otherwise omega' = (omega_cmd - omega) / tau.
    """

    def __init__(
        self,
        *,
        mass: float,
        gravity: float,
        drag: Sequence[float] = (0.0, 0.0, 0.0),
        R: Sequence[float] | np.ndarray | None = None,
        p: Sequence[float] | None = None,
        v: Sequence[float] | None = None,
        omega: Sequence[float] | None = None,
        rate_time_constant: float | None = None,
        noise_std: float = 0.0,
        wind: Sequence[float] | None = None,
        seed: int = 0,
    ) -> None:
        if rate_time_constant is not None and rate_time_constant <= 0:
            raise ValueError("rate_time_constant must be > 0 or None")
        self.mass = float(mass)
        self.gravity = float(gravity)
        self.D = np.diag(_vec3(drag, "drag"))
        self._d_over_m = np.diag(self.D) / self.mass
        self.R = _rotation(R)
        self.p = _vec3(p, "p")
        self.v = _vec3(v, "v")
        self.omega = _vec3(omega, "omega")
        self.rate_time_constant = rate_time_constant
        self.noise_std = float(noise_std)
        self.wind = _vec3(wind, "wind")
        self.t = 0.0
        self._rng = np.random.default_rng(seed)

    def _deriv(
        self, x: np.ndarray, omega_cmd: np.ndarray, acc_body: np.ndarray, g_noise: np.ndarray
    ) -> np.ndarray:
        """d/dt of the stacked state [R (row-major 9), p, v, omega]."""
        R = x[:9].reshape(3, 3)
        v, w = x[12:15], x[15:18]
        wx, wy, wz = w
        dR = R @ np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
        # Drag in the body frame: -R D R^T (v - wind) / m, with D diagonal.
        drag = R @ (self._d_over_m * (R.T @ (v - self.wind)))
        dv = R @ acc_body - drag + g_noise
        if self.rate_time_constant is None:
            dw = np.zeros(3)
        else:
            dw = (omega_cmd - w) / self.rate_time_constant
        return np.concatenate((dR.ravel(), v, dv, dw))

    def _integrate(self, omega_cmd: np.ndarray, acc_body: np.ndarray, dt: float, substeps: int):
        if dt <= 0 or substeps < 1:
            raise ValueError("dt must be > 0 and substeps >= 1")
        if not (np.all(np.isfinite(omega_cmd)) and np.all(np.isfinite(acc_body))):
            raise ValueError("controls must be finite")
        if self.rate_time_constant is None:
            self.omega = omega_cmd.copy()
        h = dt / substeps
        gravity = np.array([0.0, 0.0, -self.gravity])
        # RK4 on the stacked state: one vector op per stage instead of one per component (this
        # runs at 250 Hz inside the simulator, next to the solver, on a shared CPU).
        x = np.concatenate((self.R.ravel(), self.p, self.v, self.omega))
        for _ in range(substeps):
            # Process noise is a zero-order-hold acceleration over each substep.
            g = gravity + self._rng.normal(0.0, self.noise_std, 3) if self.noise_std else gravity
            k1 = self._deriv(x, omega_cmd, acc_body, g)
            k2 = self._deriv(x + 0.5 * h * k1, omega_cmd, acc_body, g)
            k3 = self._deriv(x + 0.5 * h * k2, omega_cmd, acc_body, g)
            k4 = self._deriv(x + h * k3, omega_cmd, acc_body, g)
            x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            # One Newton step of the polar decomposition: R drifts by ~h^5 per step, and this
            # squares the drift away at the cost of two 3x3 products (an SVD costs 20x more).
            R = x[:9].reshape(3, 3)
            x[:9] = (R @ (1.5 * np.eye(3) - 0.5 * (R.T @ R))).ravel()
            self.t += h
        self.R = x[:9].reshape(3, 3).copy()
        self.p, self.v, self.omega = x[9:12].copy(), x[12:15].copy(), x[15:18].copy()

    def state(self) -> dict[str, list[float]]:
        """The solver's state: {"R": [w, x, y, z], "p": [...], "v": [...]} (ENU/FLU)."""
        return {
            "R": [float(x) for x in matrix_to_quat(self.R)],
            "p": [float(x) for x in self.p],
            "v": [float(x) for x in self.v],
        }


class QuadrotorPlant(RigidBodyPlant):
    """Eq. (24) with drag: thrust T along body z, body-rate input. RK4, R re-orthonormalised."""

    def __init__(
        self,
        model: QuadrotorModel,
        R: Sequence[float] | np.ndarray | None = None,
        p: Sequence[float] | None = None,
        v: Sequence[float] | None = None,
        *,
        omega: Sequence[float] | None = None,
        rate_time_constant: float | None = None,
        noise_std: float = 0.0,
        wind: list[float] | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(
            mass=model.mass,
            gravity=model.gravity,
            drag=model.drag,
            R=R,
            p=p,
            v=v,
            omega=omega,
            rate_time_constant=rate_time_constant,
            noise_std=noise_std,
            wind=wind,
            seed=seed,
        )
        self.model = model

    @property
    def hover_thrust_n(self) -> float:
        return self.mass * self.gravity

    def step(
        self, omega_cmd: Sequence[float], thrust_n: float, dt: float, substeps: int = 4
    ) -> None:
        """Advance dt seconds holding body-rate command omega_cmd (FLU rad/s) and thrust (N)."""
        acc = np.array([0.0, 0.0, float(thrust_n) / self.mass])
        self._integrate(_vec3(omega_cmd, "omega_cmd"), acc, dt, substeps)

    @classmethod
    def from_state(
        cls, model: QuadrotorModel, state: dict[str, list[float]], **kw: object
    ) -> QuadrotorPlant:
        return cls(model, R=state["R"], p=state["p"], v=state["v"], **kw)  # type: ignore[arg-type]


class UniversalPlant(RigidBodyPlant):
    """Eq. (9): u = [omega, a], a the specific force in the body frame (no drag)."""

    def __init__(
        self,
        model: UniversalModel,
        R: Sequence[float] | np.ndarray | None = None,
        p: Sequence[float] | None = None,
        v: Sequence[float] | None = None,
        **kw: object,
    ) -> None:
        super().__init__(mass=model.mass, gravity=model.gravity, R=R, p=p, v=v, **kw)  # type: ignore[arg-type]
        self.model = model

    def step(
        self, omega_cmd: Sequence[float], acc_body: Sequence[float], dt: float, substeps: int = 4
    ) -> None:
        self._integrate(_vec3(omega_cmd, "omega_cmd"), _vec3(acc_body, "acc"), dt, substeps)

    @classmethod
    def from_state(
        cls, model: UniversalModel, state: dict[str, list[float]], **kw: object
    ) -> UniversalPlant:
        return cls(model, R=state["R"], p=state["p"], v=state["v"], **kw)


class AttitudePlant:
    """A rigid body's attitude: R' = R [omega]x, J omega' = tau - omega x J omega. RK4."""

    def __init__(
        self,
        model: RigidBodyAttitudeModel,
        R: Sequence[float] | np.ndarray | None = None,
        omega: Sequence[float] | None = None,
    ) -> None:
        self.model = model
        self.J = np.asarray(model.inertia, dtype=float)
        self.R = _rotation(R)
        self.omega = _vec3(omega, "omega")
        self.t = 0.0

    def _deriv(self, R: np.ndarray, w: np.ndarray, tau: np.ndarray):
        return R @ hat(w), (tau - np.cross(w, self.J * w)) / self.J

    def step(self, torque: Sequence[float], dt: float, substeps: int = 4) -> None:
        """Advance dt seconds holding the body torque (N m)."""
        tau = _vec3(torque, "torque")
        if dt <= 0 or substeps < 1:
            raise ValueError("dt must be > 0 and substeps >= 1")
        h = dt / substeps
        for _ in range(substeps):
            R, w = self.R, self.omega
            k1 = self._deriv(R, w, tau)
            k2 = self._deriv(R + 0.5 * h * k1[0], w + 0.5 * h * k1[1], tau)
            k3 = self._deriv(R + 0.5 * h * k2[0], w + 0.5 * h * k2[1], tau)
            k4 = self._deriv(R + h * k3[0], w + h * k3[1], tau)
            self.R = orthonormalize(R + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]))
            self.omega = w + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            self.t += h

    def state(self) -> dict[str, list[float]]:
        return {
            "R": [float(x) for x in matrix_to_quat(self.R)],
            "omega": [float(x) for x in self.omega],
        }

    @classmethod
    def from_state(
        cls, model: RigidBodyAttitudeModel, state: dict[str, list[float]]
    ) -> AttitudePlant:
        return cls(model, R=state["R"], omega=state["omega"])


Plant = QuadrotorPlant | UniversalPlant | AttitudePlant


def make_plant(
    problem: Problem, state: dict[str, list[float]] | None = None, **kw: object
) -> Plant:
    """The plant for the problem's model, started at `state` (default: problem.initial_state).

    Quadrotor: step(omega, thrust_n, dt); universal: step(omega, acc_body, dt);
    rigid_body_attitude: step(torque, dt). Keyword arguments go to the plant's constructor.
    """
    x0 = state if state is not None else problem.initial_state
    model = problem.model
    if isinstance(model, QuadrotorModel):
        return QuadrotorPlant.from_state(model, x0, **kw)
    if isinstance(model, UniversalModel):
        return UniversalPlant.from_state(model, x0, **kw)
    if isinstance(model, RigidBodyAttitudeModel):
        if kw:
            raise TypeError(f"AttitudePlant takes no options, got {sorted(kw)}")
        return AttitudePlant.from_state(model, x0)
    raise TypeError(f"no plant for model {type(model).__name__}")
