"""The YAML problem file: the single source of truth for what a graphmpc problem may say.

Units are SI (m, s, rad, N, kg). Weights are standard deviations (`sigma`), as gtsam noise models
take them. Unknown keys are errors everywhere. The parts live in their own modules (model,
factors, reference, world); this one ties them together and checks what spans several of them,
including every expression's names and shapes.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from schemas import expressions as ex
from schemas import manifolds
from schemas.common import Name, Quat, Sigma, SigmaSpec, Strict, Vec3
from schemas.factors import (
    GENERIC_KINDS,
    BarrierFactor,
    CbfFactor,
    ControlBoundsFactor,
    ControlRateFactor,
    ControlReferenceFactor,
    DynamicsFactor,
    ExpressionFactor,
    Factor,
    GeofenceFactor,
    InequalityFactor,
    ReferenceFactor,
    Steps,
    TerminalFactor,
    VcbfFactor,
)
from schemas.fleet import Neighbours
from schemas.model import (
    PRESET_CONTROLS,
    PRESET_STATE,
    ExpressionModel,
    Model,
    QuadrotorModel,
    RigidBodyAttitudeModel,
    UniversalModel,
)
from schemas.px4 import SHAPES as PX4_SHAPES
from schemas.px4 import Px4Mapping
from schemas.reference import (
    TRANSLATION_REFERENCES,
    AttitudeKeyframe,
    AttitudeReference,
    CircleReference,
    FigureEightReference,
    HoverReference,
    LineReference,
    Reference,
    SetpointReference,
    Waypoint,
    WaypointsReference,
)
from schemas.world import (
    BoxGeofence,
    ConstantVelocityMotion,
    EllipticalMotion,
    Geofence,
    HalfSpace,
    HalfSpaceGeofence,
    Motion,
    Obstacle,
    StaticMotion,
)

__all__ = [
    "AttitudeKeyframe",
    "AttitudeReference",
    "BarrierFactor",
    "BoxGeofence",
    "CbfFactor",
    "CircleReference",
    "ConstantVelocityMotion",
    "ControlBoundsFactor",
    "ControlRateFactor",
    "ControlReferenceFactor",
    "ControlSpec",
    "DynamicsFactor",
    "EllipticalMotion",
    "ExpressionFactor",
    "ExpressionModel",
    "Factor",
    "FigureEightReference",
    "Geofence",
    "GeofenceFactor",
    "HalfSpace",
    "HalfSpaceGeofence",
    "Horizon",
    "HoverReference",
    "InequalityFactor",
    "LineReference",
    "LookupTable",
    "Model",
    "Motion",
    "Obstacle",
    "Problem",
    "QuadrotorModel",
    "Quat",
    "Reference",
    "ReferenceFactor",
    "RigidBodyAttitudeModel",
    "Sigma",
    "SigmaSpec",
    "SetpointReference",
    "Solver",
    "StaticMotion",
    "Steps",
    "TerminalFactor",
    "UniversalModel",
    "VcbfFactor",
    "Vec3",
    "Waypoint",
    "WaypointsReference",
    "Neighbours",
    "manifold_dim",
    "manifold_ambient",
    "TRANSLATION_REFERENCES",
]

RESERVED = {"pi", "e1", "e2", "e3", "t", "ref", "next"}


def manifold_dim(manifold: str) -> int:
    """Tangent dimension of a manifold name (SO3 → 3, SE2 → 3, R<n> → n)."""
    return manifolds.dim(manifold)


def manifold_ambient(manifold: str) -> int:
    """Numbers of a component on the wire (SO3: a quaternion, SE3: quaternion and position)."""
    return manifolds.wire_size(manifold)


class ControlSpec(Strict):
    dim: int = Field(ge=1, le=12, description="number of elements")
    min: list[float] | None = Field(None, description="lower bound per element")
    max: list[float] | None = Field(None, description="upper bound per element")
    reference: list[float] | None = Field(
        None,
        description="target of the control_reference factor (default zero; presets use "
        "the reference's feed-forward)",
    )

    @model_validator(mode="after")
    def _bounds(self) -> ControlSpec:
        for name in ("min", "max", "reference"):
            b = getattr(self, name)
            if b is not None:
                if len(b) != self.dim:
                    raise ValueError(f"{name} must have {self.dim} elements (dim), got {len(b)}")
        if self.min is not None and self.max is not None:
            if any(lo > hi for lo, hi in zip(self.min, self.max, strict=True)):
                raise ValueError("min must be <= max element-wise")
        return self


class Horizon(Strict):
    steps: int = Field(ge=1, le=400, description="N: controls u_0..u_{N-1}, states x_0..x_N")
    dt: float = Field(gt=0.0, le=1.0, description="s between states")
    # acados' convention (docs/problem.md, "Porting from acados"): stage costs times dt
    cost_scaling: Literal["none", "dt"] = Field(
        "none",
        description="dt: every soft cost row at a step k < N counts dt times (sigma_eff = "
        "sigma / sqrt(dt)), as acados' default cost_scaling does; the terminal step, the "
        "dynamics, x_0's prior and hard rows keep their sigma; none: every row as written",
    )


MAX_TABLE_KNOTS = 10000
MAX_TABLE_OUTPUTS = 12


class LookupTable(Strict):
    """A 1-D lookup table (interp1d-style), read in expressions as ``interp(name, x)``."""

    method: Literal["linear", "bspline"] = Field(
        "linear",
        description="linear: piecewise linear; bspline: CasADi's cubic B-spline through the "
        "knots (needs 4 or more); outside [x_0, x_n] the table holds its end values",
    )
    x: list[float] = Field(
        min_length=2, max_length=MAX_TABLE_KNOTS, description="knots, strictly increasing"
    )
    values: list[float] | list[list[float]] = Field(
        description="the value at each knot (one number per knot), or one such list per output "
        "for a vector-valued table (as scipy's interp1d takes y: the last axis runs along x)"
    )

    @model_validator(mode="after")
    def _sizes(self) -> LookupTable:
        if any(b <= a for a, b in zip(self.x, self.x[1:], strict=False)):
            i = next(i for i, (a, b) in enumerate(zip(self.x, self.x[1:], strict=False)) if b <= a)
            raise ValueError(f"x must be strictly increasing: x[{i + 1}] <= x[{i}]")
        if self.method == "bspline" and len(self.x) < 4:
            raise ValueError(f"a bspline table needs at least 4 knots, got {len(self.x)}")
        rows = self.values if self.values and isinstance(self.values[0], list) else [self.values]
        if not 1 <= len(rows) <= MAX_TABLE_OUTPUTS:
            raise ValueError(f"values: 1 to {MAX_TABLE_OUTPUTS} outputs, got {len(rows)}")
        for j, row in enumerate(rows):
            if len(row) != len(self.x):  # type: ignore[arg-type]
                which = f"values[{j}]" if rows is self.values else "values"
                raise ValueError(f"{which}: needs {len(self.x)} numbers (one per knot in x)")
        return self

    @property
    def shape(self) -> tuple[int, ...]:
        """What one lookup gives: () or (outputs,)."""
        vector = self.values and isinstance(self.values[0], list) and len(self.values) > 1
        return (len(self.values),) if vector else ()


class Solver(Strict):
    type: Literal["gauss_newton", "levenberg_marquardt"] = Field(
        "gauss_newton", description="the optimiser"
    )
    mode: Literal["converge", "realtime"] = Field(
        "realtime",
        description="realtime: exactly `iterations` per tick (as acados' RTI); converge: iterate "
        "until the tolerances or max_iterations",
    )
    iterations: int = Field(2, ge=1, le=100, description="per tick in realtime mode")
    max_iterations: int = Field(20, ge=1, le=1000, description="cap in converge mode")
    relative_tolerance: float = Field(1e-4, ge=0.0, description="converge mode: cost decrease")
    absolute_tolerance: float = Field(1e-6, ge=0.0, description="converge mode: cost change")
    deadline_ms: float | None = Field(
        None, gt=0.0, description="return the best iterate so far with status deadline"
    )
    linear_solver: Literal["auto", "chain", "gtsam"] = Field(
        "auto",
        description="the Gauss-Newton step: chain, the horizon's Riccati recursion generated as "
        "native code (the model held exactly); gtsam, gtsam's elimination of the factor graph "
        "(any graph; the reference); auto: chain where it applies (the dynamics not soft)",
    )
    warm_start: Literal["shift", "none"] = Field(
        "shift", description="shift: start from the previous solution moved on by one tick"
    )
    initial_sigma: float = Field(1e-4, gt=0.0, description="prior on x_0 (P_0 of eq. 8)")
    rate_hz: float | None = Field(
        None, gt=0.0, le=1000.0, description="receding-horizon tick rate; default 1/horizon.dt"
    )
    violation_tolerance: float = Field(
        1e-3,
        ge=0.0,
        description="largest violation of a hinge row (control_bounds, cbf, vcbf, geofence, "
        "inequality, barrier), unwhitened, in the constraint's own units, that still counts as "
        "satisfied; beyond it the status is constraint_violation",
    )
    dynamics_tolerance: float = Field(
        1e-4,
        gt=0.0,
        description="largest dynamics defect |x_{k+1} ⊟ step(x_k, u_k)| (tangent units: rad, m, "
        "m/s) of a plan with the model held exactly (dynamics without soft: true); beyond it "
        "the status is constraint_violation and the plan reported is its controls flown again "
        "from x_0 through the model",
    )
    # augmented Lagrangian of the `hard: true` factors (docs/constraints.md)
    constraint_tolerance: float = Field(
        1e-3,
        gt=0.0,
        description="hard factors: largest violation, in the constraint's own units (as "
        "violation_tolerance), that counts as met; beyond it after the iteration budget the "
        "status is constraint_violation",
    )
    constraint_iterations: int = Field(
        20,
        ge=0,
        le=100,
        description="hard factors, realtime mode: Gauss-Newton iterations a tick may add to "
        "`iterations` while a hard factor is beyond constraint_tolerance",
    )
    constraint_lookahead: float = Field(
        0.1,
        ge=0.0,
        description="hard inequality rows, in the constraint's own units: a row this close to "
        "its boundary, still inactive, is linearised as active (its residual stays zero), so a "
        "Gauss-Newton step does not step across it unseen; 0: the plain hinge",
    )
    penalty_growth: float = Field(
        10.0,
        ge=1.0,
        le=1e3,
        description="hard factors: a row's penalty rho is multiplied by this when its violation "
        "did not shrink below penalty_shrink of the last one (1: fixed penalty)",
    )
    penalty_shrink: float = Field(
        0.25, gt=0.0, lt=1.0, description="hard factors: the violation decrease that keeps rho"
    )
    max_penalty_ratio: float = Field(
        1e6,
        ge=1.0,
        le=1e12,
        description="hard factors: cap on rho / rho_0, rho_0 the initial penalty (1 / window^2, "
        "docs/constraints.md), whatever the factor's sigma",
    )


class Problem(Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", description="also the default instance name")
    description: str = Field("", description="free text")
    model: Model = Field(description="expression, quadrotor, universal or rigid_body_attitude")
    state: dict[Name, str] = Field(description=f"component name -> manifold: {manifolds.NAMES}")
    controls: dict[Name, ControlSpec] = Field(description="control name -> ControlSpec")
    horizon: Horizon = Field(description="N steps of dt seconds")
    reference: Reference = Field(
        description="hover, line, circle, figure_eight, waypoints, setpoint or attitude"
    )
    factors: list[Factor] = Field(min_length=1, description="the cost: residuals and hinges")
    obstacles: list[Obstacle] = Field(default_factory=list, description="spheres, cylinders")
    geofence: Geofence | None = Field(None, description="box or half-spaces")
    neighbours: Neighbours | None = Field(
        None,
        description="other graphmpc instances whose published plans this one avoids "
        "(docs/fleet.md)",
    )
    initial_state: dict[str, list[float]] = Field(
        description="component -> wire value (SO3: quaternion w, x, y, z), used by `solve` and "
        "the simulator"
    )
    solver: Solver = Field(default_factory=Solver, description="defaults if omitted")
    tables: dict[Name, LookupTable] = Field(
        default_factory=dict, description="lookup tables the expressions read as interp(name, x)"
    )
    px4: Px4Mapping | None = Field(
        None,
        description="how the plan becomes one MAVSDK offboard setpoint (docs/px4.md); presets "
        "and multicopter expression models have one without it",
    )

    @field_validator("state")
    @classmethod
    def _manifolds(cls, state: dict[str, str]) -> dict[str, str]:
        for name, m in state.items():
            try:
                manifolds.spec(m)
            except ValueError as e:
                raise ValueError(f"component {name}: {e}") from None
        return state

    @model_validator(mode="after")
    def _consistent(self) -> Problem:
        if isinstance(self.model, ExpressionModel):
            self._check_expression_model()
        else:
            self._check_preset()
        self._check_names()
        self._check_initial_state()
        self._check_world()
        self._check_reference()
        self._check_factors()
        self._check_cost_scaling()
        return self

    @model_validator(mode="after")
    def _px4_expressions(self) -> Problem:
        if self.px4 is None:
            return self
        kinds = self.expression_kinds(with_ref=False)
        for name, allowed in PX4_SHAPES[self.px4.setpoint].items():
            source = getattr(self.px4, name)
            if source is None:
                continue
            shape = _check_expr(f"px4.{name}", source, kinds, None)
            if tuple(shape) not in allowed:
                want = " or ".join(ex.format_shape(a) for a in allowed)
                raise ValueError(
                    f"px4.{name}: shape {ex.format_shape(shape)} where {want} is needed"
                )
        return self

    # ------------------------------------------------------------------------- views
    @property
    def expression_model(self) -> ExpressionModel:
        """The model as expressions: a preset expanded, or the file's own."""
        m = self.model
        return m if isinstance(m, ExpressionModel) else m.expression()

    @property
    def preset(self) -> str | None:
        return None if isinstance(self.model, ExpressionModel) else self.model.type

    @property
    def position(self) -> str | None:
        """The component whose translation obstacles, geofences and paths act on."""
        m = self.expression_model
        if m.position is not None:
            return m.position
        return "p" if "p" in self.state else None

    @property
    def position_dim(self) -> int:
        pos = self.position
        if pos is None:
            return 0
        man = self.state[pos]
        return manifolds.spec(man).translation

    @property
    def control_dim(self) -> int:
        return sum(c.dim for c in self.controls.values())

    def obstacle_margins(self) -> dict[str, float]:
        """Per obstacle a cbf/vcbf factor covers: the largest margin covering it (its safety
        radius is its radius plus this; the kernel, the report and lint read it here)."""
        out: dict[str, float] = {}
        for f in self.factors:
            if isinstance(f, CbfFactor | VcbfFactor):
                for name in f.obstacles or [o.name for o in self.obstacles]:
                    out[name] = max(out.get(name, 0.0), f.margin)
        return out

    def control_slices(self) -> dict[str, slice]:
        """Each control's elements in the stacked control vector (the file's order)."""
        out, at = {}, 0
        for name, c in self.controls.items():
            out[name] = slice(at, at + c.dim)
            at += c.dim
        return out

    def control_box(self) -> tuple[list[float], list[float]]:
        """The stacked control vector's bounds per element: the file's min and max, -inf and
        inf where it gives none (the one place that unpacks them)."""
        lo: list[float] = []
        hi: list[float] = []
        for c in self.controls.values():
            lo += list(c.min) if c.min else [float("-inf")] * c.dim
            hi += list(c.max) if c.max else [float("inf")] * c.dim
        return lo, hi

    def factor(self, kind: str) -> Any:
        return next((f for f in self.factors if f.type == kind), None)

    def rate_hz(self) -> float:
        return self.solver.rate_hz or 1.0 / self.horizon.dt

    def velocity_component(self, component: str) -> str | None:
        """The state component that is `component`'s derivative (p: v), if the model says so."""
        f = self.expression_model.dynamics.get(component)
        if isinstance(f, str) and f.strip() in self.state and f.strip() != component:
            return f.strip()
        return None

    def expression_kinds(self, with_ref: bool = True) -> dict[str, ex.Kind]:
        """What each name of the expression language stands for in this problem."""
        env: dict[str, ex.Kind] = {"t": ()}
        for name, value in self.expression_model.parameters.items():
            env[name] = _value_shape(value)
        for name, tab in self.tables.items():  # a clash is _check_names' error, not a shape's
            env.setdefault(name, ex.Table(tab.shape))
        for name, man in self.state.items():
            s = manifolds.spec(man)
            env[name] = ex.Group(man) if man in manifolds.GROUPS else _vector(s.dim)
        for name, c in self.controls.items():
            env[name] = _vector(c.dim)
        if with_ref and self.position is not None:
            d = self.position_dim
            env["ref"] = ex.Namespace({"position": (d,), "velocity": (d,), "yaw": ()})
        return env

    def position_velocity_uses_controls(self) -> bool:
        pos = self.position
        if pos is None:
            return False
        node = ex.parse(self.expression_model.dynamics[pos])
        return bool(ex.free_names(node) & set(self.controls))

    # ------------------------------------------------------------------------ checks
    def _check_preset(self) -> None:
        kind = self.model.type
        need_state = PRESET_STATE[kind]
        if self.state != need_state:
            want = ", ".join(f"{k}: {v}" for k, v in need_state.items())
            raise ValueError(f"state: model {kind} needs exactly the components {{{want}}}")
        need_ctrl = PRESET_CONTROLS[kind]
        got_ctrl = {k: c.dim for k, c in self.controls.items()}
        if got_ctrl != need_ctrl:
            want = ", ".join(f"{k} (dim {v})" for k, v in need_ctrl.items())
            raise ValueError(f"controls: model {kind} needs exactly the controls {want}")

    def _check_expression_model(self) -> None:
        m = self.expression_model
        missing = [c for c in self.state if c not in m.dynamics]
        extra = [c for c in m.dynamics if c not in self.state]
        if missing:
            raise ValueError(f"model.dynamics: no entry for state component {missing[0]!r}")
        if extra:
            raise ValueError(f"model.dynamics.{extra[0]}: not a state component")
        if m.position is not None:
            if m.position not in self.state:
                raise ValueError(f"model.position: {m.position!r} is not a state component")
            man = self.state[m.position]
            if not manifolds.spec(man).translation:
                raise ValueError(f"model.position: {m.position} is {man}; needs R2, R3, SE2 or SE3")
        kinds = self.expression_kinds(with_ref=False)
        for c, f in m.dynamics.items():
            _check_expr(f"model.dynamics.{c}", f, kinds, (manifolds.dim(self.state[c]),))

    def _check_names(self) -> None:
        params = set(self.expression_model.parameters)
        seen: dict[str, str] = {}
        for where, names in (
            ("state", self.state),
            ("controls", self.controls),
            ("model.parameters", params),
            ("tables", set(self.tables)),
        ):
            for n in names:
                if n in RESERVED or n in ex.FUNCTIONS:
                    raise ValueError(
                        f"{where}.{n}: {n!r} is a reserved name of the expression language"
                    )
                if n in seen and not (self.preset and where == "model.parameters"):
                    raise ValueError(f"{where}.{n}: the name is already used in {seen[n]}")
                seen.setdefault(n, where)

    def _check_initial_state(self) -> None:
        if set(self.initial_state) != set(self.state):
            raise ValueError(f"initial_state: needs exactly the components {sorted(self.state)}")
        for name, value in self.initial_state.items():
            try:
                manifolds.spec(self.state[name]).check_wire(value)
            except ValueError as e:
                raise ValueError(f"initial_state.{name}: {e}") from None

    def _check_world(self) -> None:
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise ValueError("obstacles: names must be unique")
        d = self.position_dim
        if (self.obstacles or self.geofence is not None) and d == 0:
            raise ValueError("obstacles and geofence need a model with a position")
        for i, o in enumerate(self.obstacles):
            if len(o.center) != d:
                raise ValueError(
                    f"obstacles[{i}].center: needs {d} numbers (the position's dimension)"
                )
            if isinstance(o.motion, ConstantVelocityMotion) and len(o.motion.velocity) != d:
                raise ValueError(f"obstacles[{i}].motion.velocity: needs {d} numbers")
        if self.neighbours is not None:
            if d == 0:
                raise ValueError("neighbours: needs a model with a position")
            if self.neighbours.gamma > 0 and self.position_velocity_uses_controls():
                raise ValueError(
                    f"neighbours.gamma: the velocity-extended barrier needs a position velocity "
                    f"that is a function of the state; {self.position}'s depends on the controls "
                    "(use gamma: 0, the distance CBF)"
                )
        if self.geofence is not None:
            for j, hs in enumerate(self.geofence.halfspaces()):
                if len(hs.normal) != d:
                    raise ValueError(
                        f"geofence: plane {j} needs a {d}-D normal (the position's dimension)"
                    )

    def _reference_targets(self) -> set[str]:
        """The components the problem's reference gives a target for."""
        ref = self.reference
        if isinstance(ref, SetpointReference):
            return set(ref.state)
        if isinstance(ref, AttitudeReference):
            rot = next((c for c, m in self.state.items() if m == "SO3"), None)
            if rot is None:
                return set()
            rate = self.velocity_component(rot)
            return {rot} | ({rate} if rate else set())
        pos = self.position
        if pos is None:
            return set()
        out = {pos} | {c for c, m in self.state.items() if m in ("SO2", "SO3")}
        vel = self.velocity_component(pos)
        return out | ({vel} if vel else set())

    def _check_reference(self) -> None:
        ref = self.reference
        if isinstance(ref, AttitudeReference) and "SO3" not in self.state.values():
            raise ValueError("reference: attitude keyframes need an SO3 state component")
        if ref.type in TRANSLATION_REFERENCES:
            if self.position is None:
                raise ValueError(f"reference: a {ref.type} path needs a model with a position")
            d = self.position_dim
            for path, pts in _reference_points(ref):
                if len(pts) != d:
                    raise ValueError(
                        f"reference.{path}: needs {d} numbers (the position's dimension)"
                    )
        if isinstance(ref, SetpointReference):
            for c, value in ref.state.items():
                if c not in self.state:
                    raise ValueError(f"reference.state.{c}: not a state component")
                try:
                    manifolds.spec(self.state[c]).check_wire(value)
                except ValueError as e:
                    raise ValueError(f"reference.state.{c}: {e}") from None

    def _check_factors(self) -> None:
        kinds = [f.type for f in self.factors]
        if kinds.count("dynamics") != 1:
            raise ValueError("factors: exactly one dynamics factor is needed")
        for single in ("reference", "terminal", "control_rate", "control_bounds", "geofence"):
            if kinds.count(single) > 1:
                raise ValueError(f"factors: at most one {single} factor")
        dynamics = self.factors[kinds.index("dynamics")]
        if dynamics.soft and self.solver.linear_solver == "chain":
            raise ValueError(
                "solver.linear_solver: chain holds the model exactly; with soft: true dynamics "
                "use gtsam (or auto)"
            )
        if self.control_dim == 0 and self.solver.linear_solver == "chain":
            raise ValueError("solver.linear_solver: chain needs at least one control")
        m = self.control_dim
        names = {o.name for o in self.obstacles}
        targets = self._reference_targets()
        generic_names: set[str] = set()
        for i, f in enumerate(self.factors):
            where = f"factors[{i}]"
            if isinstance(f, ReferenceFactor | TerminalFactor) or (
                isinstance(f, DynamicsFactor) and f.sigma is not None
            ):
                for comp, s in (f.sigma or {}).items():
                    if comp not in self.state:
                        raise ValueError(f"{where}.sigma: unknown state component {comp!r}")
                    d = manifold_dim(self.state[comp])
                    if isinstance(s, list) and len(s) != d:
                        raise ValueError(f"{where}.sigma.{comp}: needs {d} sigmas, got {len(s)}")
                    if isinstance(f, ReferenceFactor | TerminalFactor) and comp not in targets:
                        raise ValueError(
                            f"{where}.sigma.{comp}: the {self.reference.type} reference gives no "
                            f"target for {comp!r} (a setpoint reference can)"
                        )
                if isinstance(f, DynamicsFactor) and set(f.sigma or {}) != set(self.state):
                    raise ValueError(f"{where}.sigma: needs every state component")
            if isinstance(f, DynamicsFactor) and f.sigma is None and f.sigma_acc is not None:
                self._check_eq11(where)
            if isinstance(f, ControlRateFactor | ControlReferenceFactor):
                if isinstance(f.sigma, list) and len(f.sigma) != m:
                    raise ValueError(f"{where}.sigma: needs {m} sigmas (one per control element)")
            if isinstance(f, CbfFactor | VcbfFactor | GeofenceFactor):
                if self.position is None:
                    raise ValueError(f"{where}: {f.type} needs a model with a position")
            if isinstance(f, VcbfFactor) and self.position_velocity_uses_controls():
                raise ValueError(
                    f"{where}: vcbf needs a position velocity that is a function of the state; "
                    f"{self.position}'s depends on the controls (use cbf or barrier)"
                )
            if isinstance(f, CbfFactor | VcbfFactor):
                for name in f.obstacles or []:
                    if name not in names:
                        known = ", ".join(o.name for o in self.obstacles) or "none"
                        raise ValueError(
                            f"{where}.obstacles: unknown obstacle {name!r} (known: {known})"
                        )
            if isinstance(f, ControlBoundsFactor):
                if all(c.min is None and c.max is None for c in self.controls.values()):
                    raise ValueError(f"{where}: control_bounds needs controls with min or max")
            if isinstance(f, GeofenceFactor) and self.geofence is None:
                raise ValueError(f"{where}: geofence factor needs a geofence")
            if f.type in GENERIC_KINDS:
                if f.name in generic_names:
                    raise ValueError(f"{where}.name: {f.name!r} is already a factor's name")
                generic_names.add(f.name)
                self._check_generic(where, f)

    def _check_cost_scaling(self) -> None:
        # control_rate is gtsam's own C++ factor (service/graph.py), built from its sigma as
        # written: scaling it belongs there; until then the combination is refused, not ignored
        if self.horizon.cost_scaling == "dt" and self.factor("control_rate") is not None:
            raise ValueError(
                "horizon.cost_scaling: dt does not scale a control_rate factor yet; write its "
                "sigma as sigma / sqrt(dt) with cost_scaling: none"
            )

    def _check_eq11(self, where: str) -> None:
        # a position/velocity pair: an R<n> component whose derivative is another R<n> one
        pairs = {
            c: w
            for c, m in self.state.items()
            if m.startswith("R") and (w := self.velocity_component(c)) and self.state[w] == m
        }
        for c, man in self.state.items():
            chained = c in pairs or c in pairs.values()
            if man not in ("SO2", "SO3") and not (man.startswith("R") and chained):
                raise ValueError(
                    f"{where}: eq. (11) noise (sigma_acc, sigma_omega) covers rotations and "
                    f"position/velocity pairs; component {c!r} ({man}) needs an explicit sigma"
                )

    def _check_generic(self, where: str, f: Any) -> None:
        kinds = self.expression_kinds()
        field = {"expression": "residual", "inequality": "expr", "barrier": "h"}[f.type]
        source = getattr(f, field)
        shape = _check_expr(f"{where}.{field}", source, kinds, None)
        if f.type == "barrier" and shape not in ((), (1,)):
            raise ValueError(f"{where}.h: shape {ex.format_shape(shape)} where () is needed")
        if len(shape) > 1:
            raise ValueError(
                f"{where}.{field}: a residual is a scalar or a vector, got {ex.format_shape(shape)}"
            )
        rows = shape[0] if shape else 1
        sigmas = [("sigma", f.sigma)]
        if f.type == "inequality":
            sigmas += [("upper", f.upper), ("lower", f.lower)]
        for name, s in sigmas:
            if isinstance(s, list) and len(s) != rows:
                raise ValueError(f"{where}.{name}: needs {rows} numbers (the expression's rows)")
        uses_u = bool(ex.free_names(ex.parse(source)) & set(self.controls))
        steps = getattr(f, "steps", "all")
        N = self.horizon.steps
        if steps == "terminal" and uses_u:
            raise ValueError(f"{where}.steps: terminal has no control; the expression reads one")
        if isinstance(steps, list):
            a, b = steps
            last = N - 1 if uses_u else N
            if not a <= b <= last:
                raise ValueError(f"{where}.steps: needs 0 <= a <= b <= {last}, got [{a}, {b}]")


def _vector(n: int) -> tuple[int, ...]:
    return () if n == 1 else (n,)


def _value_shape(value: Any) -> tuple[int, ...]:
    if not isinstance(value, list):
        return ()
    if value and isinstance(value[0], list):
        return (len(value), len(value[0]))
    return (len(value),)


def _check_expr(path: str, source: Any, kinds: dict, expected: tuple[int, ...] | None):
    try:
        node = ex.parse(source)
        if expected is None:
            return ex.infer(node, kinds)
        return ex.check(node, kinds, expected)
    except ex.ExpressionError as e:
        raise ValueError(f"{path}: {e}") from None


def _reference_points(ref: Any) -> list[tuple[str, list[float]]]:
    if isinstance(ref, HoverReference):
        return [("position", ref.position)]
    if isinstance(ref, LineReference):
        return [("start", ref.start), ("end", ref.end)]
    if isinstance(ref, WaypointsReference):
        return [(f"points[{i}].position", p.position) for i, p in enumerate(ref.points)]
    return []
