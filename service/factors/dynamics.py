"""Eq. (10) dynamics factor between x_k, u_k and x_{k+1}, residual and Jacobians from the model."""

from __future__ import annotations

import gtsam
import numpy as np

from schemas.problem import DynamicsFactor
from service.batch import callback
from service.factors.noise import sigmas
from service.models import RigidBodyAttitude, RigidBodyModel


def dynamics_noise(model: object, spec: DynamicsFactor, dt: float) -> gtsam.noiseModel.Base:
    if spec.sigma is None:
        cov = model.paper_covariance(dt, spec.sigma_acc, spec.sigma_omega, spec.regularization)  # type: ignore[attr-defined]
        return gtsam.noiseModel.Gaussian.Covariance(cov)
    rows = model.residual_rows()  # type: ignore[attr-defined]
    s = np.zeros(sum(sl.stop - sl.start for sl in rows.values()))
    for comp, sl in rows.items():
        s[sl] = sigmas(spec.sigma[comp], sl.stop - sl.start)
    return gtsam.noiseModel.Diagonal.Sigmas(s)


def rigid_body_dynamics(
    model: RigidBodyModel,
    keys0: dict[str, int],
    u: int,
    keys1: dict[str, int],
    dt: float,
    noise,
    cache: tuple | None = None,
) -> gtsam.CustomFactor:
    """`cache` = (Batch, DynamicsFamily, row): while armed the callback hands out its row."""
    kR0, kp0, kv0 = keys0["R"], keys0["p"], keys0["v"]
    kR1, kp1, kv1 = keys1["R"], keys1["p"], keys1["v"]
    residual = model.dynamics_residual

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        return residual(
            values.atRot3(kR0).matrix(),
            values.atPoint3(kp0),
            values.atVector(kv0),
            values.atVector(u),
            values.atRot3(kR1).matrix(),
            values.atPoint3(kp1),
            values.atVector(kv1),
            dt,
            H,
        )

    return gtsam.CustomFactor(noise, [kR0, kp0, kv0, u, kR1, kp1, kv1], callback(error, cache))


def attitude_dynamics(
    model: RigidBodyAttitude, keys0: dict[str, int], u: int, keys1: dict[str, int], dt: float, noise
) -> gtsam.CustomFactor:
    kR0, kw0, kR1, kw1 = keys0["R"], keys0["omega"], keys1["R"], keys1["omega"]
    residual = model.dynamics_residual

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        return residual(
            values.atRot3(kR0).matrix(),
            values.atVector(kw0),
            values.atVector(u),
            values.atRot3(kR1).matrix(),
            values.atVector(kw1),
            dt,
            H,
        )

    return gtsam.CustomFactor(noise, [kR0, kw0, u, kR1, kw1], error)


def dynamics_factor(
    model: object, keys0: dict, u: int, keys1: dict, dt: float, noise, cache: tuple | None = None
):
    if isinstance(model, RigidBodyAttitude):
        return attitude_dynamics(model, keys0, u, keys1, dt, noise)
    return rigid_body_dynamics(model, keys0, u, keys1, dt, noise, cache)  # type: ignore[arg-type]
