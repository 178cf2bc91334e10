"""The dashboard's camera and grid frame what the problem file places (web.framing)."""

from __future__ import annotations

import math

import numpy as np

from schemas.load import load_problem
from service.lint import path_samples, safety_radii
from web.framing import FOV, frame, frame_problem, scene_points


def _sees(f, p: np.ndarray, aspect: float = 1.6) -> bool:
    """p is inside the camera's view cone (vertical and horizontal half-angles)."""
    forward = f.look_at - f.position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = p - f.position
    z = d @ forward
    half_h = math.atan(math.tan(FOV / 2) * aspect)
    return z > 0 and abs(d @ up) / z < math.tan(FOV / 2) and abs(d @ right) / z < math.tan(half_h)


def test_the_boat_ten_metres_out_is_framed_with_its_buoys() -> None:
    boat = load_problem("problems/boat.yaml")
    f = frame_problem(boat, path_samples(boat), safety_radii(boat), planar=True)
    assert np.linalg.norm(f.look_at[:2] - [11.0, 4.5]) < 2.0  # not the origin
    for o in boat.obstacles:
        assert _sees(f, np.array([*o.center, 0.25]))
    assert _sees(f, np.array([10.0, 0.0, 0.0]))  # where it starts
    assert _sees(f, np.array([12.5, 9.5, 0.0]))  # where it ends
    lo, hi = f.grid_center[:2] - f.grid_size / 2, f.grid_center[:2] + f.grid_size / 2
    assert np.all(lo < [9.0, -0.5]) and np.all(hi > [13.0, 10.0])


def test_every_point_of_each_shipped_scene_is_in_view() -> None:
    for name in ("circle", "car", "rover", "multi_obstacle", "boat", "figure_eight"):
        p = load_problem(f"problems/{name}.yaml")
        pts = scene_points(p, path_samples(p), safety_radii(p))
        f = frame(pts, planar=p.position_dim == 2)
        assert all(_sees(f, q) for q in pts), name


def test_a_larger_scene_puts_the_camera_further_away_and_the_grid_coarser() -> None:
    small = frame(np.array([[0.0, 0.0, 0.0], [2.0, 2.0, 0.0]]), planar=True)
    large = frame(np.array([[0.0, 0.0, 0.0], [60.0, 40.0, 0.0]]), planar=True)
    assert np.linalg.norm(large.position - large.look_at) > 10 * np.linalg.norm(
        small.position - small.look_at
    )
    assert large.cell > small.cell and large.grid_size >= 64.0
