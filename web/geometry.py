"""Plan → numpy arrays the scene draws (positions, attitudes, obstacle tracks)."""

from __future__ import annotations

import numpy as np

from schemas.messages import Components


def positions(steps: list[Components], component: str = "p") -> np.ndarray:
    """(n, 3) positions; the SE3 translation if the state is a pose; zeros if there is none
    (an attitude-only problem still gets a vehicle frame at the origin)."""
    out = np.zeros((len(steps), 3))
    for i, s in enumerate(steps):
        if component in s and len(s[component]) >= 3:
            out[i] = s[component][:3]
        else:
            pose = next((v for v in s.values() if len(v) == 7), None)
            if pose is not None:
                out[i] = pose[4:7]
    return out


def attitude(state: Components) -> np.ndarray:
    """The state's orientation as a unit quaternion w, x, y, z (identity if it has none)."""
    q = state.get("R")
    if q is None:
        q = next((v[:4] for v in state.values() if len(v) in (4, 7)), [1.0, 0.0, 0.0, 0.0])
    q = np.asarray(q[:4], dtype=float)
    n = np.linalg.norm(q)
    return q / n if n > 1e-9 else np.array([1.0, 0.0, 0.0, 0.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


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


def plane_patch(
    normal: np.ndarray, offset: float, center: np.ndarray, size: float
) -> tuple[np.ndarray, np.ndarray]:
    """A square (vertices, faces) on n·p = offset, centred on the projection of `center`."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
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
