"""Dynamics models; each owns its discrete step, its residual and that residual's Jacobians."""

from __future__ import annotations

from schemas.problem import QuadrotorModel, RigidBodyAttitudeModel, UniversalModel
from service.models.attitude import RigidBodyAttitude
from service.models.quadrotor import Quadrotor
from service.models.rigid_body import RigidBodyModel
from service.models.universal import Universal

Model = Quadrotor | Universal | RigidBodyAttitude


def make_model(spec: QuadrotorModel | UniversalModel | RigidBodyAttitudeModel) -> Model:
    if isinstance(spec, QuadrotorModel):
        return Quadrotor(spec)
    if isinstance(spec, UniversalModel):
        return Universal(spec)
    return RigidBodyAttitude(spec)


__all__ = ["Model", "Quadrotor", "RigidBodyAttitude", "RigidBodyModel", "Universal", "make_model"]
