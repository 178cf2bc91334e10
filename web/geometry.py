"""Plan → numpy arrays the scene draws (positions, attitudes, obstacle tracks).

Which state component is the position, and which the orientation, comes from the problem
(`Body.of`): an R3/R2 vector, or the translation of an SE3/SE2 pose; a 2-D position is drawn at
z = 0 and an SE2/SO2 heading as a yaw. Before the problem is known the scene guesses the
quadrotor layout (`p`, `R`, or any 7-number pose). Quaternion arithmetic is service.rotations'
(one rotation module for the solver, the simulator and the page).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.messages import Components
from service.manifolds import exp_so3
from service.rotations import matrix_to_quat, quat_normalize

# What each wire number of a component means, for plot legends.
ELEMENT_LABELS = {
    "SO2": ("θ",),
    "SE2": ("x", "y", "θ"),
    "SO3": ("qw", "qx", "qy", "qz"),
    "SE3": ("qw", "qx", "qy", "qz", "x", "y", "z"),
}


@dataclass(frozen=True)
class Body:
    """Where a plan's states keep the vehicle: its position component (None: the model has no
    position) and the component holding its orientation (None: it has none), each with its
    manifold."""

    position: str | None
    position_manifold: str = "R3"
    attitude: str | None = None
    attitude_manifold: str = "SO3"

    @classmethod
    def of(cls, state: dict[str, str], position: str | None) -> Body:
        """state: component → manifold; position: the problem's position component."""
        pos_man = state.get(position, "R3") if position else "R3"
        if pos_man in ("SE2", "SE3"):
            return cls(position, pos_man, position, pos_man)
        att = next((c for c, m in state.items() if m in ("SO3", "SE3")), None)
        att = att or next((c for c, m in state.items() if m in ("SO2", "SE2")), None)
        return cls(position, pos_man, att, state[att] if att else "SO3")

    @property
    def dim(self) -> int:
        """The position's dimension: 2 (drawn at z = 0), 3, or 0 without a position."""
        if self.position is None:
            return 0
        m = self.position_manifold
        return {"SE2": 2, "SE3": 3}.get(m, int(m[1:]) if m.startswith("R") else 3)


def element_labels(component: str, manifold: str | None, n: int) -> list[str]:
    """`pose.x`, `pose.θ`, `q[0]`, …: one label per wire number of a component."""
    names = ELEMENT_LABELS.get(manifold or "")
    if names and len(names) == n:
        return [f"{component}.{e}" for e in names]
    return [component] if n == 1 else [f"{component}[{i}]" for i in range(n)]


def _translation(value: list[float], manifold: str) -> np.ndarray:
    out = np.zeros(3)
    if manifold == "SE3" and len(value) >= 7:
        out[:] = value[4:7]
    elif manifold == "SE2" and len(value) >= 2:
        out[:2] = value[:2]
    else:
        n = min(len(value), 3)
        out[:n] = value[:n]
    return out


def positions(steps: list[Components], body: Body | None = None) -> np.ndarray:
    """(n, 3) positions: the body's position component (a 2-D one at z = 0); zeros where a step
    lacks it, or for a model without a position. Without a body: `p`, else any SE3 pose's
    translation (an attitude-only problem still gets a vehicle frame at the origin)."""
    out = np.zeros((len(steps), 3))
    if body is not None:
        if body.position is None:
            return out
        for i, s in enumerate(steps):
            value = s.get(body.position)
            if value is not None:
                out[i] = _translation(value, body.position_manifold)
        return out
    for i, s in enumerate(steps):
        if "p" in s and len(s["p"]) >= 3:
            out[i] = s["p"][:3]
        else:
            pose = next((v for v in s.values() if len(v) == 7), None)
            if pose is not None:
                out[i] = pose[4:7]
    return out


def yaw_quaternion(theta: float) -> np.ndarray:
    """A heading θ as the unit quaternion [w, x, y, z] of a yaw about z (w >= 0)."""
    return np.asarray(matrix_to_quat(exp_so3(np.array([0.0, 0.0, float(theta)]))))


def attitude(state: Components, body: Body | None = None) -> np.ndarray:
    """The state's orientation as a unit quaternion w, x, y, z (identity if it has none); an
    SE2/SO2 heading θ is a yaw about z."""
    q = None
    if body is not None:
        value = state.get(body.attitude) if body.attitude else None
        if value is not None:
            m = body.attitude_manifold
            if m == "SE2" and len(value) >= 3:
                return yaw_quaternion(value[2])
            if m == "SO2" and len(value) >= 1:
                return yaw_quaternion(value[0])
            if len(value) >= 4:
                q = value[:4]
        if q is None:
            return np.array([1.0, 0.0, 0.0, 0.0])
    else:
        q = state.get("R")
        if q is None:
            q = next((v[:4] for v in state.values() if len(v) in (4, 7)), [1.0, 0.0, 0.0, 0.0])
    try:
        return quat_normalize(q[:4])
    except ValueError:  # a zero or non-finite quaternion is no rotation: draw the identity
        return np.array([1.0, 0.0, 0.0, 0.0])


def polyline(points: np.ndarray) -> np.ndarray:
    """(n, 3) points → (n-1, 2, 3) segments joining consecutive points."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(points) < 2:
        return np.zeros((0, 2, 3), dtype=np.float32)
    return np.stack([points[:-1], points[1:]], axis=1)


def box_edges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(12, 2, 3) edges of an axis-aligned box."""
    corners = np.array(
        [[(hi if (i >> a) & 1 else lo)[a] for a in range(3)] for i in range(8)], dtype=np.float32
    )
    edges = [(i, i | (1 << a)) for i in range(8) for a in range(3) if not (i >> a) & 1]
    return np.stack([np.stack([corners[i], corners[j]]) for i, j in edges])


def lift(points: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(n, 2) or (n, 3) points → (n, 3): a 2-D point is put at height z."""
    points = np.asarray(points, dtype=float).reshape(len(points), -1)
    if points.shape[1] >= 3:
        return points[:, :3].copy()
    out = np.full((len(points), 3), z)
    out[:, : points.shape[1]] = points
    return out


def plane_patch(
    normal: np.ndarray, offset: float, center: np.ndarray, size: float
) -> tuple[np.ndarray, np.ndarray]:
    """A square (vertices, faces) on n·p = offset, centred on the projection of `center`."""
    n = np.asarray(normal, dtype=float)
    norm = np.linalg.norm(n)
    n, offset = n / norm, offset / norm
    c = center - (n @ center - offset) * n
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    h = size / 2
    vertices = np.array(
        [c + h * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    )
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    return vertices.astype(np.float32), faces


def wall_patch(
    normal: np.ndarray, offset: float, center: np.ndarray, length: float, z: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 2-D half-plane n·p <= offset as a vertical wall: (vertices, faces) of a rectangle
    `length` wide over heights z, centred on the projection of the 2-D `center`, and its
    (1, 2, 3) foot on the ground z = 0."""
    n = np.asarray(normal, dtype=float)[:2]
    norm = np.linalg.norm(n)
    n, offset = n / norm, offset / norm
    c = np.asarray(center, dtype=float)[:2]
    c = c - (n @ c - offset) * n
    a = np.array([-n[1], n[0]]) * (length / 2)
    ends = [c - a, c + a]
    vertices = np.array(
        [[*ends[0], z[0]], [*ends[1], z[0]], [*ends[1], z[1]], [*ends[0], z[1]]], dtype=np.float32
    )
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    foot = np.array([[[*ends[0], 0.0], [*ends[1], 0.0]]], dtype=np.float32)
    return vertices, faces, foot
