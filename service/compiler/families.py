"""Factor families: one residual template evaluated at a contiguous range of steps.

Every family of the paper (dynamics, CBF, vCBF, geofence, control bounds) and every generic one
(expression, inequality, barrier) is built from expressions; none is hand-derived. What a family
is and the shared machinery: service/compiler/family_base.py; the priors and dynamics:
priors.py; the constraint families (soft hinge or hard augmented Lagrangian): constraints.py.
"""

from __future__ import annotations

from schemas.problem import (
    BarrierFactor,
    CbfFactor,
    ControlBoundsFactor,
    DynamicsFactor,
    ExpressionFactor,
    GeofenceFactor,
    InequalityFactor,
    VcbfFactor,
)
from service.compiler.constraints import ConstraintFamilies
from service.compiler.family_base import BIG, Family, Var
from service.compiler.priors import PriorFamilies

__all__ = ["BIG", "Builder", "Family", "Var"]


class Builder(PriorFamilies, ConstraintFamilies):
    """Builds the families of one problem from its symbolic model."""

    def from_factors(self) -> list[Family]:
        """The families of the file's other factors, in the file's order, then its neighbours'."""
        out: list[Family] = []
        for spec in self.problem.factors:
            fam = None
            if isinstance(spec, DynamicsFactor):
                fam = self.dynamics(spec)
            elif isinstance(spec, ControlBoundsFactor):
                fam = self.control_bounds(spec)
            elif isinstance(spec, CbfFactor | VcbfFactor):
                fam = self.obstacles(spec)
            elif isinstance(spec, GeofenceFactor):
                fam = self.geofence(spec)
            elif isinstance(spec, ExpressionFactor | InequalityFactor | BarrierFactor):
                fam = self.generic(spec)
            if fam is None:
                continue
            made = [fam]
            if getattr(spec, "l1", None) is not None:
                fam.l1 = (spec.l1, spec.l1_width)
                made.append(self.l1_rows(fam, spec.l1, spec.l1_width))
            for f in made:
                out.extend(self.cost_scaled(f))
        fleet = self.neighbours()  # slots service/fleet writes per tick, after the factors
        if fleet is not None:
            out.extend(self.cost_scaled(fleet))
        return out

    def priors(self) -> list[Family]:
        """The prior families (PriorFamilies.priors), cost-scaled as the file says."""
        return [f for fam in super().priors() for f in self.cost_scaled(fam)]
