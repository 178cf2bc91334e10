"""The `factors:` of a problem file: the paper's factor types and the generic expression ones.

Each factor is a family of residual rows over the horizon's steps; a hinge row is
max(g, 0) and is zero where its constraint holds.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from schemas.common import Expr, Name, Sigma, SigmaSpec, Strict

# The same switch on every constraint kind; an equality `expression` says what it enforces itself.
Hard = Annotated[
    bool,
    Field(
        description="enforce to solver.constraint_tolerance by augmented Lagrangian instead of "
        "penalising (docs/constraints.md); sigma then leaves the solution unchanged (it scales "
        "the row's entry in residuals)"
    ),
]

# The L1 (exact penalty) option of a soft hinge (docs/constraints.md, "L1 rows"): with s the
# row's violation, the cost gains w delta (sqrt(1 + (s/delta)^2) - 1), ~ w s beyond delta
L1 = Annotated[
    float | None,
    Field(
        gt=0.0,
        description="soft rows only: adds an exact (L1) penalty of this weight per unit of "
        "violation (acados' zl), smoothed within l1_width of the boundary; none: the plain "
        "(s / sigma)^2 hinge only",
    ),
]
L1Width = Annotated[
    float,
    Field(
        gt=0.0,
        description="the violation, in the row's units, below which the L1 term is quadratic "
        "(w s^2 / (2 l1_width)) and beyond which it grows as w s",
    ),
]


class _HingeRows(Strict):
    """What every soft-or-hard hinge factor shares: its l1 option is for soft rows."""

    @model_validator(mode="after")
    def _l1_soft(self) -> _HingeRows:
        if getattr(self, "l1", None) is not None and getattr(self, "hard", False):
            raise ValueError("l1 is a soft row's penalty; a hard: true row is enforced instead")
        return self


class DynamicsFactor(Strict):
    """Eq. (10), held exactly: every Gauss-Newton step satisfies the linearised model, as a
    multiple-shooting SQP step does, so a plan is one the vehicle can fly. `soft: true` weighs it
    instead (a model-mismatch allowance), with the noise of eq. (11) through sigma_acc/sigma_omega
    or explicit per-row sigmas; without `soft` a sigma is accepted and unused (`check` says so)."""

    type: Literal["dynamics"]
    soft: bool = Field(
        False,
        description="false: the model is a constraint (x_{k+1} = step(x_k, u_k) at every step, "
        "to solver.dynamics_tolerance); true: a weighted factor whose sigmas let the plan "
        "depart from the model",
    )
    sigma_acc: Sigma | None = Field(None, description="sigma_a of eq. (11), m/s^2")
    sigma_omega: Sigma | None = Field(None, description="sigma_omega of eq. (11), rad/s")
    sigma: dict[str, SigmaSpec] | None = Field(
        None, description="explicit sigma per state component of the residual"
    )
    regularization: float = Field(
        0.05,
        gt=0.0,
        le=1.0,
        description="eq. (11) is singular (its p/v block has rank 3); this fraction of each "
        "diagonal is added so the noise model is positive definite",
    )

    @model_validator(mode="after")
    def _one_noise(self) -> DynamicsFactor:
        paper = self.sigma_acc is not None or self.sigma_omega is not None
        if paper and self.sigma is not None:
            raise ValueError("give either sigma_acc/sigma_omega (eq. 11) or sigma, not both")
        if not paper and self.sigma is None and self.soft:
            raise ValueError(
                "soft: true needs its noise: sigma_acc and sigma_omega (eq. 11) or sigma"
            )
        if paper and (self.sigma_acc is None or self.sigma_omega is None):
            raise ValueError("eq. (11) needs both sigma_acc and sigma_omega")
        return self


class ReferenceFactor(Strict):
    """Eq. (14): x_k ⊟ x_k^ref per component, k = 1..N (k = N too unless a terminal factor)."""

    type: Literal["reference"]
    sigma: dict[str, SigmaSpec] = Field(
        description="per state component the reference targets: one sigma or one per tangent "
        "row (SO3: rad, R3: m or m/s)"
    )


class TerminalFactor(Strict):
    """x_N ⊟ x_N^ref with its own sigmas (the P of eq. 4)."""

    type: Literal["terminal"]
    sigma: dict[str, SigmaSpec] = Field(description="per state component, as the reference's")


class ControlReferenceFactor(Strict):
    """u_k - u_k^ref (hover thrust, zero rates / the reference's feed-forward)."""

    type: Literal["control_reference"]
    sigma: SigmaSpec = Field(description="one, or one per control element in the file's order")


class ControlRateFactor(Strict):
    """Eq. (13): u_k - u_{k-1}."""

    type: Literal["control_rate"]
    sigma: SigmaSpec = Field(description="one, or one per control element (per step change)")


class ControlBoundsFactor(_HingeRows):
    """Eq. (12): hinge on the controls' min/max."""

    type: Literal["control_bounds"]
    sigma: Sigma = Field(description="of the hinge row, in the control's unit: small = stiff")
    hard: Hard = False
    l1: L1 = None
    l1_width: L1Width = 1e-3


class CbfFactor(_HingeRows):
    """Eq. (19): distance CBF, max(-(dh + alpha h), 0) with h = 1/d_safe - 1/d."""

    type: Literal["cbf"]
    alpha: float = Field(gt=0.0, description="1/s, class-K gain: smaller keeps more distance")
    margin: float = Field(0.0, ge=0.0, description="m added to each obstacle radius (d_safe)")
    sigma: Sigma = Field(description="of each obstacle's hinge row")
    obstacles: list[str] | None = Field(None, description="names; default all obstacles")
    hard: Hard = False
    l1: L1 = None
    l1_width: L1Width = 1e-3


class VcbfFactor(_HingeRows):
    """Eqs. (20)-(22): velocity-extended CBF with the obstacle's velocity."""

    type: Literal["vcbf"]
    alpha: float = Field(gt=0.0, description="1/s, class-K gain")
    gamma: float = Field(ge=0.0, description="s, weight of the relative velocity in h")
    margin: float = Field(0.0, ge=0.0, description="m added to each obstacle radius (d_safe)")
    sigma: Sigma = Field(description="of each obstacle's hinge row")
    obstacles: list[str] | None = Field(None, description="names; default all obstacles")
    hard: Hard = False
    l1: L1 = None
    l1_width: L1Width = 1e-3


class GeofenceFactor(_HingeRows):
    """Fig. 3b: a CBF per half-space of the problem's geofence."""

    type: Literal["geofence"]
    alpha: float = Field(gt=0.0, description="1/s, class-K gain")
    margin: float = Field(
        0.0,
        ge=0.0,
        description="m kept inside each plane: safe where normal . p <= offset - margin |normal|",
    )
    sigma: Sigma = Field(description="of each half-space's hinge row")
    hard: Hard = False
    l1: L1 = None
    l1_width: L1Width = 1e-3


Steps = (
    Literal["all", "terminal"]
    | Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=2, max_length=2)]
)
STEPS_HELP = (
    "all: every step the expression can act on (k = 1..N for a state-only expression, "
    "k = 0..N-1 when it reads controls); terminal: k = N; [a, b]: k = a..b inclusive"
)


class ExpressionFactor(Strict):
    """A user residual r(x_k, u_k) weighted by sigma: r / sigma enters the cost squared."""

    type: Literal["expression"]
    name: Name = Field(description="the residual's name in Solution.residuals")
    residual: Expr = Field(description="expression: a scalar or a vector of rows")
    sigma: SigmaSpec = Field(description="one, or one per row")
    steps: Steps = Field("all", description=STEPS_HELP)
    hard: bool = Field(
        False,
        description="enforce residual = 0 to solver.constraint_tolerance by augmented "
        "Lagrangian instead of penalising (docs/constraints.md); sigma then leaves the solution "
        "unchanged (it scales the row's entry in residuals)",
    )


class InequalityFactor(_HingeRows):
    """A hinge: max(expr - upper, 0) and/or max(lower - expr, 0), element-wise."""

    type: Literal["inequality"]
    name: Name = Field(description="the row's name in Solution.residuals")
    expr: Expr = Field(description="expression: a scalar or a vector")
    upper: float | list[float] | None = Field(None, description="expr <= upper (per row)")
    lower: float | list[float] | None = Field(None, description="expr >= lower (per row)")
    sigma: SigmaSpec = Field(description="one, or one per row, in the expression's unit")
    steps: Steps = Field("all", description=STEPS_HELP)
    hard: Hard = False
    l1: L1 = None
    l1_width: L1Width = 1e-3

    @model_validator(mode="after")
    def _a_bound(self) -> InequalityFactor:
        if self.upper is None and self.lower is None:
            raise ValueError("give upper, lower or both")
        return self


class BarrierFactor(_HingeRows):
    """A CBF on any h(x) >= 0: max(-(dh/dt + alpha h), 0), dh/dt by automatic differentiation
    along the model's dynamics."""

    type: Literal["barrier"]
    name: Name = Field(description="the row's name in Solution.residuals")
    h: Expr = Field(description="scalar expression of the state, safe where h >= 0")
    alpha: float = Field(gt=0.0, description="1/s, class-K gain")
    sigma: Sigma = Field(description="of the hinge row")
    hard: Hard = False
    l1: L1 = None
    l1_width: L1Width = 1e-3


Factor = Annotated[
    DynamicsFactor
    | ReferenceFactor
    | TerminalFactor
    | ControlReferenceFactor
    | ControlRateFactor
    | ControlBoundsFactor
    | CbfFactor
    | VcbfFactor
    | GeofenceFactor
    | ExpressionFactor
    | InequalityFactor
    | BarrierFactor,
    Field(discriminator="type"),
]
GENERIC_KINDS = ("expression", "inequality", "barrier")
# the kinds that may be `hard: true` (augmented Lagrangian, service/augmented_lagrangian.py)
HARD_KINDS = frozenset(
    {"control_bounds", "cbf", "vcbf", "geofence", "expression", "inequality", "barrier"}
)
# the one-sided kinds: each row is a hinge max(g, 0), zero where its constraint holds
HINGE_KINDS = frozenset({"control_bounds", "cbf", "vcbf", "geofence", "inequality", "barrier"})
