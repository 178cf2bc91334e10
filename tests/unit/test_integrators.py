"""The model's integrators on the manifold: rk4 (Runge-Kutta-Munthe-Kaas) is fourth order on
SO(3) when the body rate changes within a step; euler first order; both against a reference
made of many small rk4 steps."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.problem import Problem
from service.compiler.program import Program
from service.manifolds import manifold

RATE = {"R": "omega", "omega": "(torque - cross(omega, J * omega)) / J"}


def attitude(integrator: str, dt: float) -> Program:
    return Program(
        Problem.model_validate(
            {
                "name": "spin",
                "model": {
                    "type": "expression",
                    "parameters": {"J": [0.05, 0.06, 0.04]},
                    "dynamics": RATE,
                    "integrator": integrator,
                },
                "state": {"R": "SO3", "omega": "R3"},
                "controls": {"torque": {"dim": 3}},
                "horizon": {"steps": 1, "dt": dt},
                "reference": {"type": "setpoint", "state": {"R": [1, 0, 0, 0]}},
                "factors": [{"type": "dynamics", "sigma": {"R": 0.1, "omega": 0.1}}],
                "initial_state": {"R": [1, 0, 0, 0], "omega": [0, 0, 0]},
            }
        ),
        backend="casadi",
    )


def error(integrator: str, dt: float, x: dict, u: np.ndarray) -> float:
    fine = attitude("rk4", dt / 64)
    want = x
    for _ in range(64):
        want = fine.step(want, u, 0.0)
    got = attitude(integrator, dt).step(x, u, 0.0)
    so3 = manifold("SO3")
    return float(np.linalg.norm(so3.local(want["R"], got["R"])))


@pytest.mark.parametrize(("integrator", "order"), [("rk4", 4), ("euler", 1)])
def test_order_on_so3_with_a_changing_rate(integrator: str, order: int) -> None:
    x = {
        "R": manifold("SO3").retract(np.eye(3), np.array([0.3, -0.2, 0.5])),
        "omega": np.array([2.0, -1.0, 3.0]),
    }
    u = np.array([0.05, -0.02, 0.03])
    coarse, fine = error(integrator, 0.2, x, u), error(integrator, 0.1, x, u)
    # local error ~ dt^(order + 1): halving dt divides it by 2^(order + 1)
    assert coarse / fine > 0.6 * 2 ** (order + 1), (coarse, fine)
