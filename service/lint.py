"""Warnings for a problem that validates but cannot be flown as written (`graphmpc check`).

Pure functions of a Problem; each warning names the field it is about:

- the initial state or the reference path outside a geofence half-space (normal . p <= offset
  is the safe side, less the geofence factor's margin);
- the initial state or the reference path inside an obstacle's safety radius (radius plus the
  largest margin of the cbf/vcbf factors that cover it), the obstacle where the file's motion
  puts it at that time;
- a control reference (`controls.<name>.reference`, or a preset's feed-forward along the path)
  outside the control's min/max;
- a dynamics sigma that is not used (the model is held exactly unless `soft: true`), and a
  control with no min/max although a control_bounds factor bounds the controls.

None of these is an error: a CBF may be meant to steer the vehicle off a path that crosses an
obstacle. They are what a user most often gets wrong (a geofence normal pointing the wrong way).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.problem import (
    CircleReference,
    FigureEightReference,
    GeofenceFactor,
    HoverReference,
    LineReference,
    Problem,
    SetpointReference,
    WaypointsReference,
)
from schemas.reference import TRANSLATION_REFERENCES

MAX_SAMPLES = 2000


@dataclass(frozen=True)
class LintWarning:
    path: str  # the field the warning is about, e.g. initial_state.p
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


def lint(problem: Problem) -> list[LintWarning]:
    """Every warning for the problem, in the order: geofence, obstacles, control bounds."""
    out: list[LintWarning] = []
    if problem.position is not None and problem.position_dim:
        start = initial_position(problem)
        path = reference_path(problem)
        out += geofence_warnings(problem, start, path)
        out += obstacle_warnings(problem, start, path)
    out += control_warnings(problem)
    out += weight_warnings(problem)
    return out


def weight_warnings(problem: Problem) -> list[LintWarning]:
    """Weights the file gives that do nothing: a dynamics sigma without `soft: true` (the
    model is a constraint) and a control_bounds factor over a control with no min/max."""
    out: list[LintWarning] = []
    for i, f in enumerate(problem.factors):
        if f.type == "dynamics" and not f.soft:
            given = [k for k in ("sigma", "sigma_acc", "sigma_omega") if getattr(f, k) is not None]
            if given:
                out.append(
                    LintWarning(
                        f"factors[{i}].{given[0]}",
                        "not used: the model is held exactly (every plan satisfies it to "
                        "solver.dynamics_tolerance); add soft: true to weigh it instead",
                    )
                )
        if f.type == "control_bounds":
            for name, c in problem.controls.items():
                if c.min is None and c.max is None:
                    out.append(
                        LintWarning(
                            f"controls.{name}",
                            f"no min or max: factors[{i}] (control_bounds) bounds nothing here",
                        )
                    )
    return out


# ----------------------------------------------------------------------------- positions
def initial_position(problem: Problem) -> np.ndarray | None:
    """The translation of the initial state's position component (wire form)."""
    return _translation(problem, problem.initial_state.get(problem.position or ""))


def _translation(problem: Problem, wire: list[float] | None) -> np.ndarray | None:
    if wire is None:
        return None
    man = problem.state[problem.position or ""]
    d = problem.position_dim
    x = np.asarray(wire, float)
    if man == "SE2":
        return x[:2]
    if man == "SE3":
        return x[4:7]
    return x[:d]


def path_duration(problem: Problem) -> float:
    """How long the reference path takes (one lap of a circle or figure eight)."""
    ref = problem.reference
    if isinstance(ref, LineReference):
        dist = float(np.linalg.norm(np.subtract(ref.end, ref.start)))
        return dist / ref.speed
    if isinstance(ref, CircleReference):
        return 2 * math.pi * ref.radius / ref.speed
    if isinstance(ref, FigureEightReference):
        return ref.period
    if isinstance(ref, WaypointsReference):
        return ref.points[-1].t
    return 0.0


def reference_path(problem: Problem) -> list[tuple[float, np.ndarray]]:
    """(t, position) along the reference path, sampled at the horizon's dt (a setpoint with a
    position gives its one point; an attitude reference none)."""
    ref = problem.reference
    d = problem.position_dim
    if isinstance(ref, SetpointReference):
        p = _translation(problem, ref.state.get(problem.position or ""))
        return [] if p is None else [(0.0, p)]
    if ref.type not in TRANSLATION_REFERENCES:
        return []
    if isinstance(ref, HoverReference):
        return [(0.0, np.asarray(ref.position, float)[:d])]
    from service.reference import ReferenceTrajectory

    traj = ReferenceTrajectory(problem)
    duration = path_duration(problem)
    n = min(MAX_SAMPLES, max(2, int(math.ceil(duration / problem.horizon.dt)) + 1))
    return [(float(t), traj.kinematics(float(t)).p[:d]) for t in np.linspace(0, duration, n)]


PATH_POINTS = 400  # ProblemInfo.path's samples at most: a polyline to draw, not a trajectory


def path_samples(problem: Problem) -> list[list[float]]:
    """The reference path as ProblemInfo carries it: [t, position...] rows, reference_path's
    samples thinned to PATH_POINTS (the ends kept)."""
    samples = reference_path(problem)
    if len(samples) > PATH_POINTS:
        step = (len(samples) - 1) / (PATH_POINTS - 1)
        samples = [samples[round(i * step)] for i in range(PATH_POINTS)]
    return [[float(t), *map(float, p)] for t, p in samples]


# ------------------------------------------------------------------------------ geofence
def geofence_warnings(
    problem: Problem, start: np.ndarray | None, path: list[tuple[float, np.ndarray]]
) -> list[LintWarning]:
    if problem.geofence is None:
        return []
    factor = next((f for f in problem.factors if isinstance(f, GeofenceFactor)), None)
    margin = factor.margin if factor is not None else 0.0
    out = []
    for j, hs in enumerate(problem.geofence.halfspaces()):
        n = np.asarray(hs.normal, float)
        limit = hs.offset - margin * float(np.linalg.norm(n))
        where = _plane(problem, j)
        rule = f"normal . p <= {_fmt(limit)} is the safe side"
        if margin:
            rule += f" (offset {_fmt(hs.offset)} less the margin {_fmt(margin)})"
        if start is not None and float(n @ start) > limit + 1e-9:
            out.append(
                LintWarning(
                    f"initial_state.{problem.position}",
                    f"{_vec(start)} is outside {where}: normal . p = {_fmt(float(n @ start))}, "
                    f"{rule}",
                )
            )
        bad = [(t, p) for t, p in path if float(n @ p) > limit + 1e-9]
        if bad:
            t, p = bad[0]
            out.append(
                LintWarning(
                    f"reference.{problem.reference.type}",
                    f"the path leaves {where} ({len(bad)} of {len(path)} samples, first at t = "
                    f"{t:.2f} s, p = {_vec(p)}, normal . p = {_fmt(float(n @ p))}); {rule}",
                )
            )
    return out


def _plane(problem: Problem, j: int) -> str:
    fence = problem.geofence
    if fence is None or fence.type == "halfspaces":
        return f"geofence.planes[{j}]"
    axis, side = divmod(j, 2)
    return f"geofence ({'max' if side == 0 else 'min'}[{axis}], half-space {j})"


# ----------------------------------------------------------------------------- obstacles
def safety_radii(problem: Problem) -> dict[str, float]:
    """Per obstacle covered by a cbf/vcbf factor: radius + the largest margin covering it."""
    margins = problem.obstacle_margins()
    return {o.name: o.radius + margins[o.name] for o in problem.obstacles if o.name in margins}


def obstacle_warnings(
    problem: Problem, start: np.ndarray | None, path: list[tuple[float, np.ndarray]]
) -> list[LintWarning]:
    from service.obstacles import obstacle_truth

    radii = safety_radii(problem)
    out = []
    for i, o in enumerate(problem.obstacles):
        if o.name not in radii:
            continue
        r = radii[o.name]
        what = f"obstacles[{i}] ({o.name}, safety radius {_fmt(r)} m = radius + margin)"

        def dist(p: np.ndarray, t: float, o=o) -> float:
            c, _ = obstacle_truth(o, t)
            q = p - c
            if o.shape == "cylinder" and q.size == 3:
                q = q[:2]
            return float(np.linalg.norm(q))

        if start is not None and (d0 := dist(start, 0.0)) < r:
            out.append(
                LintWarning(
                    f"initial_state.{problem.position}",
                    f"{_vec(start)} is inside {what}: {_fmt(d0)} m from its centre",
                )
            )
        bad = [(t, p, d) for t, p in path if (d := dist(p, t)) < r]
        if bad:
            t, p, d = min(bad, key=lambda e: e[2])
            out.append(
                LintWarning(
                    f"reference.{problem.reference.type}",
                    f"the path passes inside {what} ({len(bad)} of {len(path)} samples; "
                    f"closest {_fmt(d)} m at t = {t:.2f} s, p = {_vec(p)}); the CBF will steer "
                    f"off the path there",
                )
            )
    return out


# ------------------------------------------------------------------------------ controls
def control_warnings(problem: Problem) -> list[LintWarning]:
    out = []
    for name, c in problem.controls.items():
        if c.reference is None:
            continue
        for j, x in enumerate(c.reference):
            if _outside(c, j, x):
                out.append(
                    LintWarning(
                        f"controls.{name}.reference[{j}]",
                        f"{_fmt(x)} lies outside [{_bound(c.min, j)}, {_bound(c.max, j)}]",
                    )
                )
    if problem.preset in ("quadrotor", "universal") and problem.reference.type != "attitude":
        out += _feed_forward_warnings(problem)
    return out


def _feed_forward_warnings(problem: Problem) -> list[LintWarning]:
    """The flatness feed-forward of a multirotor preset along the path (body rates, thrust)."""
    from service.reference import ReferenceTrajectory

    if problem.reference.type not in TRANSLATION_REFERENCES:
        return []
    traj = ReferenceTrajectory(problem)
    dt = problem.horizon.dt
    count = min(MAX_SAMPLES, int(math.ceil(path_duration(problem) / dt)) + 2)
    states = traj.window(0.0, dt, count)
    u = np.asarray(traj.controls(states, dt), float)
    out = []
    at = 0
    for name, c in problem.controls.items():
        for j in range(c.dim):
            col = u[:, at + j]
            bad = [k for k, x in enumerate(col) if _outside(c, j, float(x))]
            if bad:
                k = max(bad, key=lambda k: abs(col[k]))
                out.append(
                    LintWarning(
                        f"controls.{name}",
                        f"the reference's feed-forward {name}[{j}] = {_fmt(float(col[k]))} at "
                        f"t = {k * dt:.2f} s lies outside [{_bound(c.min, j)}, "
                        f"{_bound(c.max, j)}] ({len(bad)} of {len(col)} steps): the path is "
                        f"too fast for the bounds",
                    )
                )
        at += c.dim
    return out


def _outside(c, j: int, x: float) -> bool:
    lo = c.min[j] if c.min is not None else -math.inf
    hi = c.max[j] if c.max is not None else math.inf
    return not lo - 1e-9 <= x <= hi + 1e-9


def _bound(b: list[float] | None, j: int) -> str:
    return "unbounded" if b is None else _fmt(b[j])


def _fmt(x: float) -> str:
    x = round(x, 6)
    return f"{x + 0.0:.4g}"  # + 0.0: no "-0"


def _vec(p: np.ndarray) -> str:
    return "[" + ", ".join(_fmt(float(x)) for x in p) + "]"
