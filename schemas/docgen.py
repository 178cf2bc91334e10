"""docs/problem.md, the problem-file reference, generated from the pydantic models.

    .venv/bin/python -m schemas.docgen          # rewrite docs/problem.md
    .venv/bin/python -m schemas.docgen --check  # exit 1 when it is stale (tests do this too)

Every block of the file gets its fields (type, default, constraint, description, from the
models) and a short example, which tests/unit/test_problem_doc.py validates against its model.
"""

from __future__ import annotations

import argparse
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

import annotated_types as at
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from schemas import factors as fa
from schemas import fleet as fl
from schemas import model as mo
from schemas import problem as pr
from schemas import px4 as px
from schemas import reference as re_
from schemas import world as wo

NAME_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]*$"
OUT = Path(__file__).resolve().parent.parent / "docs" / "problem.md"

# (section title, anchor text, model, example of the block as YAML text, one-line intro)
Block = tuple[str, type[BaseModel], str, str]

TOP: Block = (
    "The file",
    pr.Problem,
    "",
    "One mapping; unknown keys are errors everywhere. Units are SI (m, s, rad, N, kg); every "
    "weight is a standard deviation (`sigma`). A full file is in the README and in `problems/`.",
)

SECTIONS: list[tuple[str, str, list[Block]]] = [
    (
        "model",
        "`model:` is an expression model (any robot) or a preset that expands to one.",
        [
            (
                "model: expression",
                mo.ExpressionModel,
                "model:\n  type: expression\n  position: pose\n  parameters: {L: 0.3}\n"
                '  dynamics: {pose: "[v, 0, w]"}\n  integrator: rk4',
                "",
            ),
            (
                "model: quadrotor",
                mo.QuadrotorModel,
                "model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}",
                "Needs `state: {R: SO3, p: R3, v: R3}` and "
                "`controls: {omega: dim 3, thrust: dim 1}`.",
            ),
            (
                "model: universal",
                mo.UniversalModel,
                "model: {type: universal, gravity: 9.81}",
                "Needs `state: {R: SO3, p: R3, v: R3}` and `controls: {omega: dim 3, acc: dim 3}`.",
            ),
            (
                "model: rigid_body_attitude",
                mo.RigidBodyAttitudeModel,
                "model: {type: rigid_body_attitude, inertia: [0.02, 0.02, 0.04]}",
                "Needs `state: {R: SO3, omega: R3}` and `controls: {torque: dim 3}`.",
            ),
        ],
    ),
    (
        "state, controls, horizon",
        "`state:` maps each component name to its manifold (`R<n>`, `SO2`, `SE2`, `SO3`, `SE3`); "
        "`controls:` maps each control name to a ControlSpec.",
        [
            (
                "controls.<name>",
                pr.ControlSpec,
                "controls:\n  omega: {dim: 3, min: [-3, -3, -3], max: [3, 3, 3]}\n"
                "  thrust: {dim: 1, min: [0.0], max: [25.0], reference: [9.81]}",
                "",
            ),
            (
                "horizon",
                pr.Horizon,
                "horizon: {steps: 20, dt: 0.05, cost_scaling: dt}",
                "**Porting from acados.** acados weighs each stage cost by its time step and the "
                "terminal cost by 1 (its default `cost_scaling`), with least-squares terms "
                "`1/2 |y - y_ref|^2_W`. `cost_scaling: dt` does the same, so acados' weights carry "
                "over as `sigma = 1/sqrt(W_ii)` (a stage row then weighs as `sigma_eff = sigma / "
                "sqrt(dt)`; the terminal factor's `sigma = 1/sqrt(W_e,ii)` as is). Scaled: the "
                "reference, control_reference and soft expression rows and the soft hinges (acados "
                "scales slack penalties too) at k < N. Not scaled: the dynamics (a constraint "
                "here), x_0's prior, `hard: true` rows and every row at k = N. Without it, port "
                "by hand: `sigma = 1/sqrt(dt W_ii)` per stage row. A `control_rate` factor is "
                "refused with `cost_scaling: dt` (gtsam's own factor, not scaled yet). "
                "`problems/pendulum_on_cart.yaml` and `problems/chain_mass_*.yaml` are ports.",
            ),
        ],
    ),
    (
        "reference",
        "`reference:` is one of these, chosen by `type`. Path references (hover, line, circle, "
        "figure_eight, waypoints) give positions in the position's dimension (2 or 3 numbers).",
        [
            (
                "reference: hover",
                re_.HoverReference,
                "reference: {type: hover, position: [0, 0, 1]}",
                "",
            ),
            (
                "reference: line",
                re_.LineReference,
                "reference: {type: line, start: [-3, 0, 1], end: [3, 0, 1], speed: 1.0}",
                "",
            ),
            (
                "reference: circle",
                re_.CircleReference,
                "reference: {type: circle, radius: 2.0, speed: 1.5, height: 1.0}",
                "",
            ),
            (
                "reference: figure_eight",
                re_.FigureEightReference,
                "reference: {type: figure_eight, size: [3.0, 2.0], period: 12.0, height: 1.2}",
                "",
            ),
            (
                "reference: waypoints",
                re_.WaypointsReference,
                "reference:\n  type: waypoints\n  points:\n"
                "    - {t: 0.0, position: [0.0, 0.0, 1.0]}\n"
                "    - {t: 5.0, position: [4.0, 0.0, 1.5]}",
                "",
            ),
            (
                "reference.points[]",
                re_.Waypoint,
                "points:\n  - {t: 0.0, position: [0.0, 0.0]}",
                "",
            ),
            (
                "reference: setpoint",
                re_.SetpointReference,
                "reference: {type: setpoint, state: {x: [0.0], theta: [0.0]}}",
                "",
            ),
            (
                "reference: attitude",
                re_.AttitudeReference,
                "reference:\n  type: attitude\n  keyframes:\n    - {t: 0.0, q: [1, 0, 0, 0]}\n"
                "    - {t: 4.0, q: [0.0872, 0, 0.9962, 0]}",
                "",
            ),
            (
                "reference.keyframes[]",
                re_.AttitudeKeyframe,
                "keyframes:\n  - {t: 0.0, q: [1, 0, 0, 0]}",
                "",
            ),
        ],
    ),
    (
        "factors",
        "`factors:` is a list; each entry is one of these, chosen by `type`. Exactly one "
        "`dynamics`; at most one of reference, terminal, control_rate, control_bounds, geofence. "
        "Hinge factors (control_bounds, cbf, vcbf, geofence, inequality, barrier) are zero where "
        "their constraint holds; a solve that violates one beyond `solver.violation_tolerance` "
        "has status `constraint_violation`.",
        [
            (
                "factors: dynamics",
                fa.DynamicsFactor,
                "- {type: dynamics, sigma_acc: 0.1, sigma_omega: 0.1}",
                "",
            ),
            (
                "factors: reference",
                fa.ReferenceFactor,
                "- {type: reference, sigma: {R: 0.5, p: 0.1, v: 0.5}}",
                "",
            ),
            (
                "factors: terminal",
                fa.TerminalFactor,
                "- {type: terminal, sigma: {R: 0.3, p: 0.05, v: 0.3}}",
                "",
            ),
            (
                "factors: control_reference",
                fa.ControlReferenceFactor,
                "- {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}",
                "",
            ),
            (
                "factors: control_rate",
                fa.ControlRateFactor,
                "- {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}",
                "",
            ),
            (
                "factors: control_bounds",
                fa.ControlBoundsFactor,
                "- {type: control_bounds, sigma: 0.01}",
                "",
            ),
            (
                "factors: cbf",
                fa.CbfFactor,
                "- {type: cbf, alpha: 0.6, margin: 0.2, sigma: 0.05, obstacles: [pillar]}",
                "`d_safe` is the obstacle's radius plus `margin`; `obstacles:` lists obstacle "
                "names (default: all).",
            ),
            (
                "factors: vcbf",
                fa.VcbfFactor,
                "- {type: vcbf, alpha: 2.0, gamma: 0.3, margin: 0.2, sigma: 0.05}",
                "As cbf, with `gamma` weighting the relative velocity (eqs. 20-22); `obstacles:` "
                "lists obstacle names (default: all).",
            ),
            (
                "factors: geofence",
                fa.GeofenceFactor,
                "- {type: geofence, alpha: 2.0, margin: 0.2, sigma: 0.005}",
                "One CBF row per half-space of the problem's `geofence:` (needed); the safe side "
                "of each is `normal . p <= offset - margin * |normal|`.",
            ),
            (
                "factors: expression",
                fa.ExpressionFactor,
                '- {type: expression, name: upright, residual: "theta", sigma: 0.1,'
                " steps: terminal}",
                "",
            ),
            (
                "factors: inequality",
                fa.InequalityFactor,
                '- {type: inequality, name: speed, expr: "norm(v)", upper: 3.0, sigma: 0.01}',
                "`l1` (on every soft hinge: control_bounds, cbf, vcbf, geofence, inequality, "
                "barrier) adds an exact-penalty row per hinge row, named `<name>.l1[k]`: "
                "`w delta (sqrt(1 + (s/delta)^2) - 1)` for violation s, `w = l1`, `delta = "
                "l1_width` (docs/constraints.md, L1 rows).",
            ),
            (
                "factors: barrier",
                fa.BarrierFactor,
                '- {type: barrier, name: floor, h: "p[2] - 0.2", alpha: 2.0, sigma: 0.01}',
                "",
            ),
        ],
    ),
    (
        "obstacles",
        "`obstacles:` is a list; centres and velocities have the position's dimension (2-D: "
        "discs). `velocity: [...]` is shorthand for `motion: {type: constant_velocity, "
        "velocity: [...]}`. Within the horizon the solver predicts each obstacle at constant "
        "velocity.",
        [
            (
                "obstacles[]",
                wo.Obstacle,
                "obstacles:\n"
                "  - {name: ball, shape: sphere, center: [0.0, 2.0, 1.0], radius: 0.3}\n"
                "  - {name: pole, shape: cylinder, center: [2.0, 0.0, 0.0], radius: 0.2,"
                " velocity: [0.0, 0.5, 0.0]}",
                "",
            ),
            ("motion: static", wo.StaticMotion, "motion: {type: static}", ""),
            (
                "motion: constant_velocity",
                wo.ConstantVelocityMotion,
                "motion: {type: constant_velocity, velocity: [0.0, 0.5, 0.0]}",
                "",
            ),
            (
                "motion: elliptical",
                wo.EllipticalMotion,
                "motion: {type: elliptical, semi_axes: [1.5, 1.0], speed: 2.4, phase: 0.0}",
                "",
            ),
        ],
    ),
    (
        "geofence",
        "`geofence:` (optional; the `geofence` factor enforces it). **The safe side of every "
        "half-space is `normal . p <= offset`**: a normal points out of the allowed region. "
        "`graphmpc check` warns when the initial state or the reference path is outside.",
        [
            (
                "geofence: box",
                wo.BoxGeofence,
                "geofence: {type: box, min: [-5.0, -4.0, 0.2], max: [5.0, 4.0, 3.0]}",
                "Expands to two half-spaces per axis: `max[i]` then `min[i]`.",
            ),
            (
                "geofence: halfspaces",
                wo.HalfSpaceGeofence,
                "geofence:\n  type: halfspaces\n  planes:\n"
                "    - {normal: [0, 0, 1], offset: 3.0}    # z <= 3\n"
                "    - {normal: [0, 0, -1], offset: -0.2}  # z >= 0.2",
                "",
            ),
            (
                "geofence.planes[]",
                wo.HalfSpace,
                "planes:\n  - {normal: [1, 0, 0], offset: 4.0}   # x <= 4",
                "",
            ),
        ],
    ),
    (
        "neighbours",
        "`neighbours:` (optional) other graphmpc instances to avoid through the plans they "
        "publish on `graphmpc/@v1/<instance>/plan` (docs/fleet.md): each neighbour's latest plan "
        "is a moving obstacle at this horizon's step times, kept `radius + own_radius + margin` "
        "away by the distance CBF of `cbf` (hard or soft). `slots` rows are compiled and "
        "switched on or off per tick, so neighbours come and go without a recompile.",
        [
            (
                "neighbours",
                fl.Neighbours,
                'neighbours:\n  instances: ["rover_*"]\n  slots: 3\n  radius: 0.3\n'
                "  margin: 0.1\n  alpha: 2.0\n  sigma: 0.02\n  hard: true\n"
                "  speed_bound: 1.5",
                "",
            ),
        ],
    ),
    (
        "tables",
        "`tables:` (optional) names 1-D lookup tables with their data, read in any expression as "
        "`interp(name, x)` for a scalar x (a track's curvature along its arc length, a thrust "
        "curve). CasADi's interpolant: C is generated for it and Jacobians are exact. Outside "
        "`[x[0], x[-1]]` a table holds its end values (the argument is clamped, so the slope "
        "there is zero). A table's name shares the namespace of state, controls and parameters.",
        [
            (
                "tables.<name>",
                pr.LookupTable,
                "tables:\n  kappa:\n    method: linear\n    x: [0.0, 4.0, 5.0, 8.0, 9.0]\n"
                "    values: [0.0, 0.0, 0.5, 0.5, 0.0]",
                "A vector-valued table gives one list per output: `values: [[x0, x1, ...], "
                "[y0, y1, ...]]` makes `interp(name, s)` a 2-vector.",
            ),
        ],
    ),
    (
        "solver",
        "`solver:` (optional; every field has a default).",
        [
            (
                "solver",
                pr.Solver,
                "solver: {type: gauss_newton, mode: realtime, iterations: 2}",
                "",
            ),
        ],
    ),
    (
        "px4",
        "`px4:` (optional) maps the plan onto one MAVSDK offboard setpoint, with expressions over "
        "the state, the controls and the model's parameters (world ENU, body FLU; the bridge "
        "converts to NED/FRD). The quadrotor and universal presets, and an expression model "
        "written as the quadrotor (`R: omega`, `p: v`, a `thrust` control with parameters m and "
        "g) map to `attitude_rate` without it. docs/px4.md says which ones the bridge flies.",
        [
            (
                "px4: attitude_rate",
                px.AttitudeRateMapping,
                "px4:\n  setpoint: attitude_rate\n  body_rate: omega\n"
                "  thrust: 'thrust / (m * g) * 0.5'",
                "Multicopters: PX4's body rates and collective thrust.",
            ),
            (
                "px4: velocity_body",
                px.VelocityBodyMapping,
                "px4: {setpoint: velocity_body, velocity: '[v, 0, 0]', yaw_rate: w}",
                "Rovers and boats: PX4's body velocity and yaw rate.",
            ),
            (
                "px4: velocity_ned",
                px.VelocityNedMapping,
                "px4: {setpoint: velocity_ned, velocity: v}",
                "",
            ),
            (
                "px4: position_ned",
                px.PositionNedMapping,
                "px4: {setpoint: position_ned, position: p}",
                "",
            ),
        ],
    ),
]


def blocks() -> list[Block]:
    """Every documented block, the file itself first."""
    return [TOP] + [b for _, _, bs in SECTIONS for b in bs]


# ----------------------------------------------------------------------------- rendering
def type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Annotated:
        flat = [
            x for m in args[1:] for x in ([m, *m.metadata] if isinstance(m, FieldInfo) else [m])
        ]
        if args[0] is str and any(getattr(m, "pattern", None) == NAME_PATTERN for m in flat):
            return "name"  # schemas.common.Name: an identifier
        inner = type_name(args[0])
        meta = [m for a in args[1:] for m in _metadata(a)]
        return f"{inner} ({', '.join(meta)})" if meta else inner
    if origin is Literal:
        return " \\| ".join(f"`{a}`" for a in args)
    if origin in (Union, types.UnionType):
        parts = [a for a in args if a is not type(None)]
        out = " or ".join(type_name(a) for a in parts)
        return out + (" or null" if len(parts) < len(args) else "")
    if origin is list:
        return f"list of {type_name(args[0])}" if args else "list"
    if origin is dict:
        return f"mapping {type_name(args[0])} → {type_name(args[1])}"
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return tp.__name__
    return {float: "number", int: "integer", str: "string", bool: "boolean"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _metadata(m: Any) -> list[str]:
    if isinstance(m, FieldInfo):
        return [x for a in m.metadata for x in _metadata(a)]
    names = {
        at.Gt: (">", "gt"),
        at.Ge: ("≥", "ge"),
        at.Lt: ("<", "lt"),
        at.Le: ("≤", "le"),
        at.MinLen: ("length ≥", "min_length"),
        at.MaxLen: ("length ≤", "max_length"),
    }
    for cls, (sym, attr) in names.items():
        if isinstance(m, cls):
            return [f"{sym} {getattr(m, attr)}"]
    pattern = getattr(m, "pattern", None)
    if pattern:
        return [f"pattern `{pattern}`"]
    return []


def _constraint(f: FieldInfo) -> str:
    parts = [x for m in f.metadata for x in _metadata(m)]
    return ", ".join(parts)


def _description(f: FieldInfo, tp: Any) -> str:
    if f.description:
        return f.description
    for a in typing.get_args(tp)[1:] if typing.get_origin(tp) is typing.Annotated else ():
        if isinstance(a, FieldInfo) and a.description:
            return a.description
    return ""


def _default(f: FieldInfo) -> str:
    if f.default_factory is not None:
        try:
            value = f.default_factory()  # type: ignore[call-arg]
        except TypeError:
            return "(computed)"
        if isinstance(value, BaseModel):
            return "every field's default"
        return f"`{value}`"
    if f.default is PydanticUndefined:
        return "**required**"
    if f.default is None:
        return "`null`"
    if isinstance(f.default, bool):
        return f"`{str(f.default).lower()}`"
    return f"`{f.default}`"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ") if "\\|" not in text else text


def render_block(title: str, model: type[BaseModel], example: str, intro: str) -> list[str]:
    out = [f"### `{title}`", ""]
    doc = (model.__doc__ or "").strip()
    if doc and not doc.startswith(("The YAML problem", "Usage docs")):
        out += [" ".join(doc.split()), ""]
    if intro:
        out += [intro, ""]
    out += ["| field | type | default | constraint | description |", "|---|---|---|---|---|"]
    hints = typing.get_type_hints(model, include_extras=True)
    for name, f in model.model_fields.items():
        tp = hints.get(name, f.annotation)
        out.append(
            f"| `{name}` | {_cell(type_name(tp))} | {_default(f)} | {_cell(_constraint(f))} | "
            f"{_cell(_description(f, tp))} |"
        )
    if example:
        out += ["", "```yaml", example, "```"]
    return out + [""]


def render() -> str:
    lines = [
        "# The problem file",
        "",
        "<!-- generated by `python -m schemas.docgen` from the pydantic models in schemas/; "
        "do not edit by hand (tests/unit/test_problem_doc.py fails when it is stale) -->",
        "",
        "A graphmpc problem is one YAML file, validated by the pydantic models in "
        "[`schemas/`](../schemas/) (JSON Schema: "
        "[`schemas/json/problem.schema.json`](../schemas/json/problem.schema.json)). "
        "`graphmpc check FILE` names every error by field (`reference.points: Field required`) "
        "and warns about a file that validates but cannot be flown as written (initial state or "
        "path outside the geofence or inside an obstacle's safety radius, a control reference "
        "outside its bounds); `--strict` makes warnings fail. The expression language of "
        "`expression` models and factors is described in the README.",
        "",
        "Contents: " + ", ".join(f"[{s}](#{_anchor(s)})" for s, _, _ in SECTIONS) + ".",
        "",
    ]
    title, model, example, intro = TOP
    lines += ["## " + title, "", intro, ""]
    lines += render_block("(top level)", model, example, "")[2:]
    for section, intro, bs in SECTIONS:
        lines += [f"## {section}", "", intro, ""]
        for b in bs:
            lines += render_block(*b)
    return "\n".join(lines).rstrip() + "\n"


def _anchor(title: str) -> str:
    return "".join(c for c in title.lower().replace(" ", "-") if c.isalnum() or c in "-_")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m schemas.docgen", description=__doc__)
    ap.add_argument("--check", action="store_true", help="exit 1 if docs/problem.md is stale")
    args = ap.parse_args(argv)
    text = render()
    current = OUT.read_text() if OUT.exists() else None
    if args.check:
        if current != text:
            print(f"{OUT} is stale: run python -m schemas.docgen", file=sys.stderr)
            return 1
        return 0
    if current != text:
        OUT.write_text(text)
        print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
