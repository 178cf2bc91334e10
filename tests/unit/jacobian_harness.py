"""One harness for every manifold and every factor: analytic Jacobians against central
differences taken along each variable's retraction.

The compiler differentiates r(X ⊞ δ) at δ = 0 with X ⊞ δ = X Exp(δ), gtsam's retraction. So the
numerical Jacobian of a factor perturbs every variable through gtsam's own `retract` of its type
(Rot2, Pose2, Rot3, Pose3, Vector) — never through a wire form or a quaternion — and differences
the whitened error. gtsam's C++ factors (priors, control rate) and the compiled CustomFactors are
treated alike.

Points are the numeric points of `service.manifolds` (R<n>/SO2/SE2 flat arrays, SO3 3x3, SE3 4x4).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from schemas.factors import HINGE_KINDS
from service.graph import CompiledProblem
from service.manifolds import Manifold, manifold

MANIFOLDS = ("R1", "R3", "SO2", "SE2", "SO3", "SE3")
EPS = 1e-6  # central-difference step along the tangent


# ------------------------------------------------------------------------------ points
def random_tangent(m: Manifold, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    return rng.normal(size=m.dim) * scale


def random_point(m: Manifold, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A point spread over the manifold: rotations anywhere, translations ~ N(0, scale²)."""
    if m.name == "SO2":
        return np.array([rng.uniform(-np.pi, np.pi)])
    if m.name == "SE2":
        return np.array([*rng.normal(size=2) * scale, rng.uniform(-np.pi, np.pi)])
    if m.name == "SO3":
        return gtsam.Rot3.Expmap(_ball(rng, 3)).matrix()
    if m.name == "SE3":
        X = np.eye(4)
        X[:3, :3] = gtsam.Rot3.Expmap(_ball(rng, 3)).matrix()
        X[:3, 3] = rng.normal(size=3) * scale
        return X
    return rng.normal(size=m.dim) * scale


def _ball(rng: np.random.Generator, n: int, radius: float = np.pi - 0.05) -> np.ndarray:
    """A rotation vector of angle below `radius` (Log stays away from its cut at pi)."""
    w = rng.normal(size=n)
    return w / np.linalg.norm(w) * rng.uniform(0.0, radius)


def translation(m: Manifold, x: np.ndarray) -> np.ndarray:
    """The position of a point of a position-carrying manifold (R2/R3, SE2, SE3)."""
    if m.name == "SE2":
        return np.asarray(x[:2])
    if m.name == "SE3":
        return np.asarray(x[:3, 3])
    return np.asarray(x)


def point_distance(m: Manifold, a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over the kernel columns; angles of SO2/SE2 compared modulo 2 pi."""
    d = np.asarray(m.to_data(a), float) - np.asarray(m.to_data(b), float)
    if m.name in ("SO2", "SE2"):
        d[-1] = np.arctan2(np.sin(d[-1]), np.cos(d[-1]))
    return float(np.max(np.abs(d)))


# ----------------------------------------------------------------- gtsam as the reference
def _values(m: Manifold, x: np.ndarray, key: int = 0) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(key, m.gtsam.value(x))
    return v


def gtsam_retract(m: Manifold, x: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """gtsam's retraction of the point's gtsam type, through Values.retract (what GN applies)."""
    vv = gtsam.VectorValues()
    vv.insert(0, np.asarray(delta, float))
    out = _values(m, x).retract(vv)
    return m.gtsam.point(m.gtsam.at(out, 0))


def gtsam_local(m: Manifold, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """gtsam's localCoordinates(a, b) of the points' gtsam type."""
    return np.asarray(_values(m, a).localCoordinates(_values(m, b)).at(0))


# ---------------------------------------------------------------------- factor numerics
def key_manifolds(compiled: CompiledProblem) -> dict[int, Manifold]:
    """Every variable's manifold: state components' types, controls as R<m>."""
    out = {}
    for keys in compiled.state_keys:
        for c, key in keys.items():
            out[key] = compiled.manifolds[c]
    controls = manifold(f"R{compiled.problem.control_dim}")
    for key in compiled.control_keys:
        out[key] = controls
    return out


def _sub_values(values: gtsam.Values, keys: Iterable[int], mans: dict[int, Manifold]):
    sub = gtsam.Values()
    for key in keys:
        sub.insert(key, mans[key].gtsam.at(values, key))
    return sub


def perturb(values: gtsam.Values, key: int, m: Manifold, delta: np.ndarray) -> gtsam.Values:
    """A copy of `values` with `key` moved to X ⊞ δ by gtsam's retraction of its type."""
    out = gtsam.Values(values)
    if m.name.startswith("R"):
        out.update(key, values.atVector(key) + delta)
    else:
        out.update(key, m.gtsam.at(values, key).retract(delta))
    return out


def numeric_jacobian(
    factor: gtsam.NonlinearFactor,
    values: gtsam.Values,
    mans: dict[int, Manifold],
    eps: float = EPS,
) -> np.ndarray:
    """Central differences of the whitened error along every key's tangent, keys in order."""
    keys = list(factor.keys())
    sub = _sub_values(values, keys, mans)
    blocks = []
    for key in keys:
        m = mans[key]
        cols = []
        for j in range(m.dim):
            e = np.zeros(m.dim)
            e[j] = eps
            plus = np.asarray(factor.whitenedError(perturb(sub, key, m, e)))
            minus = np.asarray(factor.whitenedError(perturb(sub, key, m, -e)))
            cols.append((plus - minus) / (2 * eps))
        blocks.append(np.column_stack(cols))
    return np.hstack(blocks)


def linearized(
    factor: gtsam.NonlinearFactor, values: gtsam.Values
) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of the factor's Gaussian linearisation: A whitened Jacobian, b = -whitened error."""
    A, b = factor.linearize(values).jacobian()
    return np.asarray(A), np.asarray(b)


def mismatch(A: np.ndarray, N: np.ndarray) -> float:
    """max |A - N| relative to max(1, max |N|): the factor's own scale sets the tolerance."""
    assert A.shape == N.shape, (A.shape, N.shape)
    return float(np.max(np.abs(A - N), initial=0.0) / max(1.0, float(np.max(np.abs(N), initial=0))))


# --------------------------------------------------------------------- problem sampling
def random_values(
    compiled: CompiledProblem,
    rng: np.random.Generator,
    scale: float | dict[str, float] = 1.0,
    control_scale: float = 2.0,
) -> gtsam.Values:
    """A random point of every variable; `scale` per component (translations, R<n>)."""
    values = gtsam.Values()
    for keys in compiled.state_keys:
        for c, key in keys.items():
            s = scale.get(c, 1.0) if isinstance(scale, dict) else scale
            m = compiled.manifolds[c]
            values.insert(key, m.gtsam.value(random_point(m, rng, s)))
    for key in compiled.control_keys:
        values.insert(key, rng.normal(size=compiled.problem.control_dim) * control_scale)
    return values


def place_obstacles_near(
    compiled: CompiledProblem, values: gtsam.Values, rng: np.random.Generator
) -> None:
    """Move every obstacle row's predicted centre next to its step's position, moving, with a
    random safe distance, so that the CBF hinges switch on for a good share of rows."""
    prog = compiled.program
    pos = prog.model.position
    if pos is None:
        return
    m = compiled.manifolds[pos]
    d = compiled.problem.position_dim
    for fam, buf in zip(prog.families, prog.params, strict=True):
        if fam.param_kind != "obstacles":
            continue
        L = fam.layout
        for j, k in enumerate(fam.steps):
            p = translation(m, m.gtsam.point(m.gtsam.at(values, compiled.state_keys[k][pos])))
            for name in fam.obstacles:
                buf[L[f"obstacle.{name}.centre"], j] = p + rng.normal(size=d) * 0.6
                buf[L[f"obstacle.{name}.velocity"], j] = rng.normal(size=d) * 1.5
                buf[L[f"obstacle.{name}.safe"], j] = 0.3 + rng.uniform(0.0, 0.8)


@dataclass
class Report:
    """What one problem's sweep saw: the worst mismatch per kind and the hinge rows active."""

    worst: dict[str, float] = field(default_factory=dict)
    active_rows: dict[str, int] = field(default_factory=dict)
    rows: dict[str, int] = field(default_factory=dict)
    factors: dict[str, int] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)


def entries_of(compiled: CompiledProblem) -> dict[int, list[tuple[str, str, slice | None]]]:
    """Graph index -> (kind, name, rows) of every catalogue entry it holds: a compiled stage
    holds several kinds' rows (rows None: the whole factor)."""
    out: dict[int, list[tuple[str, str, slice | None]]] = {}
    for e in compiled.catalogue:
        rows = e.rows if e.family is not None else None
        out.setdefault(e.index, []).append((e.kind, e.name, rows))
    return out


def check_jacobians(
    compiled: CompiledProblem,
    values: gtsam.Values,
    report: Report,
    tol: float,
    eps: float = EPS,
) -> None:
    """Every factor of the graph (disarmed: each evaluates its own step) against central
    differences, row group by row group; results accumulate into `report`."""
    assert not compiled.batch.armed
    mans = key_manifolds(compiled)
    for index, entries in entries_of(compiled).items():
        factor = compiled.graph.at(index)
        A, b = linearized(factor, values)
        N = numeric_jacobian(factor, values, mans, eps)
        seen: set[tuple[str, int, int]] = set()
        for kind, name, rows in entries:
            sl = rows if rows is not None else slice(0, b.shape[0])
            if (kind, sl.start, sl.stop) in seen:  # priors per component share one name
                continue
            seen.add((kind, sl.start, sl.stop))
            err = mismatch(A[sl], N[sl])
            report.worst[kind] = max(report.worst.get(kind, 0.0), err)
            report.factors[kind] = report.factors.get(kind, 0) + 1
            report.rows[kind] = report.rows.get(kind, 0) + (sl.stop - sl.start)
            if kind in HINGE_KINDS:
                report.active_rows[kind] = report.active_rows.get(kind, 0) + int(
                    np.count_nonzero(np.abs(b[sl]) > 1e-12)
                )
            if err > tol:
                report.failures.append(f"{name}: Jacobian off by {err:.2e}")


def compiled_indices(compiled: CompiledProblem) -> list[int]:
    """Graph indices of the compiled CustomFactors (one per family step)."""
    return sorted({e.index for e in compiled.catalogue if e.family is not None})


def armed_and_direct(
    compiled: CompiledProblem, values: gtsam.Values
) -> list[tuple[int, tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]]:
    """Per compiled factor: (index, disarmed (A, b), armed (A, b)) at `values`."""
    graph = compiled.graph
    indices = compiled_indices(compiled)
    assert not compiled.batch.armed
    direct = [linearized(graph.at(i), values) for i in indices]
    compiled.prepare(values)
    with compiled.kernel_rows():
        armed = [linearized(graph.at(i), values) for i in indices]
    return list(zip(indices, direct, armed, strict=True))
