"""Control barrier function factors: distance CBF (eq. 19), velocity-extended CBF (eqs. 20-22)
and the geofence CBF (Fig. 3b). Each row is a hinge max(-(dh/dt + alpha h), 0) on one step.

The obstacle's predicted centre and velocity at the factor's step live in an `ObstacleSlot`
that the solver overwrites before every solve, so the compiled graph never changes shape.

Unlike the paper's eq. (22), dh/dt here is the full derivative along the relative motion
w = v - v_o: the gradient with respect to the relative position includes the gamma n^T w term
and the relative velocity, so the Jacobians stay right when the obstacle moves.
For a vertical cylinder every vector is projected onto the horizontal plane first.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from service.batch import callback

_PLANE = np.diag([1.0, 1.0, 0.0])


class ObstacleSlot:
    """Predicted centre and velocity of one obstacle at one step (rewritten each solve)."""

    __slots__ = ("center", "velocity", "d_safe", "margin")

    def __init__(self, radius: float, margin: float):
        self.center = np.zeros(3)
        self.velocity = np.zeros(3)
        self.margin = margin
        self.d_safe = radius + margin


def _relative(p: np.ndarray, v: np.ndarray, slot: ObstacleSlot, cylinder: bool):
    q = p - slot.center
    w = v - slot.velocity
    if cylinder:
        q = np.array([q[0], q[1], 0.0])
        w = np.array([w[0], w[1], 0.0])
    return q, w


Row = tuple[ObstacleSlot, float, float, bool]  # slot, alpha, gamma, cylinder


def _cbf_row(p: np.ndarray, v: np.ndarray, row: Row):
    """Eq. (19) for one obstacle: hinge value and its gradients in p and v."""
    slot, alpha, _, cylinder = row
    q, w = _relative(p, v, slot, cylinder)
    d = max(math.sqrt(float(q @ q)), 1e-6)
    d3 = d * d * d
    qw = float(q @ w)
    f = alpha * (1.0 / slot.d_safe - 1.0 / d) + qw / d3
    if f >= 0.0:
        return 0.0, None
    gq = alpha * q / d3 + w / d3 - 3.0 * qw * q / (d3 * d * d)
    gw = q / d3
    if cylinder:
        gq, gw = gq @ _PLANE, gw @ _PLANE
    return -f, (-gq, -gw)


def distance_cbf(kp: int, kv: int, rows: list[Row], noise, cache: tuple | None = None):
    """Eq. (19), h = 1/d_safe - 1/d and dh/dt = q^T w / d^3, one residual row per obstacle.

    All obstacles of a step share its p and v, so they share one factor (one Python callback
    per linearisation however many obstacles there are)."""
    n = len(rows)

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        p, v = values.atPoint3(kp), values.atVector(kv)
        err = np.zeros(n)
        Jp, Jv = np.zeros((n, 3)), np.zeros((n, 3))
        for i, row in enumerate(rows):
            err[i], grads = _cbf_row(p, v, row)
            if grads is not None:
                Jp[i], Jv[i] = grads
        if H is not None:
            H[0], H[1] = Jp, Jv
        return err

    return gtsam.CustomFactor(noise, [kp, kv], callback(error, cache))


def _vcbf_row(q_p: np.ndarray, v: np.ndarray, aw_full, Ha, row: Row, m: int):
    """Eqs. (20)-(22) for one obstacle: hinge value and its gradients in R, p, v, u."""
    slot, alpha, gamma, cylinder = row
    q, w = _relative(q_p, v, slot, cylinder)
    aw = np.array([aw_full[0], aw_full[1], 0.0]) if cylinder else aw_full
    d = max(math.sqrt(float(q @ q)), 1e-6)
    n = q / d
    s = float(n @ w)
    ww = float(w @ w)
    na = float(n @ aw)
    h = 1.0 / slot.d_safe - 1.0 / d + gamma * s
    hdot = s / (d * d) + gamma * (ww - s * s) / d + gamma * na
    f = hdot + alpha * h
    if f >= 0.0 or Ha is None:
        return max(-f, 0.0), None
    d3 = d * d * d
    wt = w - s * n  # w's part across n: ds/dq = wt / d
    gq = (
        alpha * q / d3
        + alpha * gamma * wt / d
        + w / d3
        - 3.0 * s * q / (d3 * d)
        - gamma * (2.0 * s * wt / (d * d) + (ww - s * s) * q / d3)
        + gamma * (aw - na * n) / d
    )
    gw = alpha * gamma * n + q / d3 + gamma * 2.0 * wt / d
    ga = gamma * n
    if cylinder:
        gq, gw, ga = gq @ _PLANE, gw @ _PLANE, ga @ _PLANE
    JaR, Jav, Jau = Ha
    return -f, (-(ga @ JaR), -gq, -(gw + ga @ Jav), -(ga @ Jau))


def vcbf(
    model: object,
    keys: dict[str, int],
    ku: int,
    rows: list[Row],
    noise,
    cache: tuple | None = None,
):
    """Eqs. (20)-(22), h = 1/d_safe - 1/d + gamma n^T w, on R, p, v of step k and u_k; one
    residual row per obstacle, all in one factor as they share the step's variables."""
    kR, kp, kv = keys["R"], keys["p"], keys["v"]
    accel_world = model.accel_world  # type: ignore[attr-defined]
    m = model.control_dim  # type: ignore[attr-defined]
    count = len(rows)

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        R = values.atRot3(kR).matrix()
        p, v, u = values.atPoint3(kp), values.atVector(kv), values.atVector(ku)
        Ha = [] if H is not None else None
        aw = accel_world(R, v, u, Ha)
        err = np.zeros(count)
        J = [np.zeros((count, 3)), np.zeros((count, 3)), np.zeros((count, 3)), np.zeros((count, m))]
        for i, row in enumerate(rows):
            err[i], grads = _vcbf_row(p, v, aw, Ha, row, m)
            if grads is not None:
                for block, g in zip(J, grads, strict=True):
                    block[i] = g
        if H is not None:
            H[0], H[1], H[2], H[3] = J
        return err

    return gtsam.CustomFactor(noise, [kR, kp, kv, ku], callback(error, cache))


def geofence_cbf(kp: int, kv: int, planes: list[tuple[np.ndarray, float]], alpha: float, noise):
    """Half-spaces n^T p <= offset (margin already taken off): h = offset - n^T p,
    dh/dt = -n^T v with n unit; one row per plane, all planes of a step in one factor."""
    normals = np.array([n / np.linalg.norm(n) for n, _ in planes])
    offsets = np.array([off / np.linalg.norm(n) for n, off in planes])

    def error(_, values: gtsam.Values, H: list | None) -> np.ndarray:
        p = values.atPoint3(kp)
        v = values.atVector(kv)
        f = alpha * (offsets - normals @ p) - normals @ v
        active = (f < 0.0)[:, None]
        if H is not None:
            H[0] = np.where(active, alpha * normals, 0.0)
            H[1] = np.where(active, normals, 0.0)
        return np.where(active[:, 0], -f, 0.0)

    return gtsam.CustomFactor(noise, [kp, kv], error)
