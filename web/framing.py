"""Where the camera and the ground grid go for a problem: everything the file places (the
reference path over its duration, the obstacles with their safety shells, a box geofence, the
vehicle's initial position) in view, from the problem alone, before any plan arrives.

A 2-D model (R2/SE2 position, drawn on the ground) is looked at from higher up, so that discs
do not hide behind each other; a 3-D one from the side and above, as before. Pure numpy: the
dashboard (web.scene) applies it at load and on every new catalogue.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.problem import BoxGeofence, Problem

FOV = 75.0 * math.pi / 180.0  # viser's default vertical field of view
MIN_RADIUS = 1.5  # m: a hover problem is a point; show a few metres around it
# Unit directions from the look-at point to the camera.
VIEW_3D = np.array([3.2, -4.7, 2.8]) / np.linalg.norm([3.2, -4.7, 2.8])
VIEW_2D = np.array([0.35, -0.75, 1.6]) / np.linalg.norm([0.35, -0.75, 1.6])
FLAT_TOP = 0.5  # m: a 2-D model's discs stand this high (web.scene.Z_FLAT)


@dataclass(frozen=True)
class Frame:
    look_at: np.ndarray  # (3,)
    position: np.ndarray  # (3,) the camera
    grid_center: np.ndarray  # (3,) on the ground, z = 0
    grid_size: float  # m, square
    cell: float  # m


def _lift(p: np.ndarray) -> np.ndarray:
    p = np.atleast_2d(np.asarray(p, dtype=float))
    return np.hstack([p, np.zeros((len(p), 3 - p.shape[1]))]) if p.shape[1] < 3 else p[:, :3]


def initial_position(problem: Problem) -> np.ndarray | None:
    """The vehicle's initial position (R2/R3, or a pose's translation), None without one."""
    pos = problem.position
    if pos is None or pos not in problem.initial_state:
        return None
    wire, man = problem.initial_state[pos], problem.state[pos]
    if man == "SE2":
        return np.array(wire[:2], dtype=float)
    if man == "SE3":
        return np.array(wire[4:7], dtype=float)  # quaternion w, x, y, z then the translation
    return np.array(wire, dtype=float)


def scene_points(
    problem: Problem,
    path: list[list[float]],
    radii: dict[str, float],
    z_range: tuple[float, float] = (0.0, 3.0),
) -> np.ndarray:
    """(n, 3) points whose bounding box holds everything the file places in the scene; `path`
    and `radii` as ProblemInfo carries them (the reference path's [t, position...] samples,
    the obstacles' safety radii)."""
    d = problem.position_dim
    pts: list[np.ndarray] = []
    if path:
        pts.append(_lift(np.array([p[1:] for p in path])))
    x0 = initial_position(problem)
    if x0 is not None:
        pts.append(_lift(x0))
    for o in problem.obstacles:
        r = radii.get(o.name, o.radius)
        c = _lift(np.array(o.center, dtype=float))[0]
        corners = np.array([[sx * r, sy * r, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        if d == 3 and o.shape == "sphere":
            corners = np.vstack([corners + [0, 0, r], corners - [0, 0, r]])
        elif d == 3:  # a vertical cylinder: drawn over the height band
            low, high = z_range[0] - c[2], z_range[1] - c[2]
            corners = np.vstack([corners + [0, 0, low], corners + [0, 0, high]])
        else:
            corners = np.vstack([corners, corners + [0, 0, FLAT_TOP]])
        pts.append(c + corners)
    fence = problem.geofence
    if isinstance(fence, BoxGeofence):
        pts.append(_lift(np.array([fence.min, fence.max], dtype=float)))
    return np.vstack(pts) if pts else np.zeros((1, 3))


def _nice(x: float) -> float:
    """1, 2 or 5 times a power of ten, at least x."""
    e = 10.0 ** math.floor(math.log10(max(x, 1e-9)))
    return next(m * e for m in (1.0, 2.0, 5.0, 10.0) if m * e >= x - 1e-12)


def frame(points: np.ndarray, planar: bool, aspect: float = 1.6) -> Frame:
    """A camera that sees the bounding sphere of `points` whole (vertical and horizontal field
    of view, for a page `aspect` wide to high), and a grid that covers them with margin."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), MIN_RADIUS)
    half = 0.5 * FOV
    half_h = math.atan(math.tan(half) * aspect)
    distance = 1.1 * radius / math.sin(min(half, half_h))
    view = VIEW_2D if planar else VIEW_3D
    span = float(np.max(hi[:2] - lo[:2])) + 4.0
    cell = _nice(span / 24.0)
    size = cell * math.ceil(span / cell)
    grid_center = np.array([round(center[0] / cell) * cell, round(center[1] / cell) * cell, 0.0])
    return Frame(center, center + distance * view, grid_center, size, cell)


def frame_problem(
    problem: Problem,
    path: list[list[float]],
    radii: dict[str, float],
    planar: bool,
    z_range: tuple[float, float] = (0.0, 3.0),
) -> Frame:
    return frame(scene_points(problem, path, radii, z_range), planar)
