"""Exp and Log of SO(2), SE(2), SO(3), SE(3) as CasADi SX expressions, exact at every angle
(small-angle Taylor branches; SO(3) Log takes its axis from R's symmetric part near pi). The
solver's kernels differentiate them, and the numeric paths are them compiled
(service/manifolds/generated.py): the project's one Lie-group implementation.

Tangent orders follow gtsam: SE2 [vx, vy, w], SE3 [w, v].
"""

from __future__ import annotations

import casadi as ca

_SMALL = 1e-8  # theta^2 below which the Taylor branch is exact to double precision


def hat2(w: ca.SX) -> ca.SX:
    return ca.vertcat(ca.horzcat(0, -w), ca.horzcat(w, 0))


def rot2(theta: ca.SX) -> ca.SX:
    c, s = ca.cos(theta), ca.sin(theta)
    return ca.vertcat(ca.horzcat(c, -s), ca.horzcat(s, c))


def _safe(x2: ca.SX, small: ca.SX) -> ca.SX:
    """x2 where the exact branch is taken, 1 where the series is: the branch not taken must have
    finite derivatives too, or reverse-mode AD multiplies 0 by inf (the "double where" of AD)."""
    return ca.if_else(small, 1.0, x2)


def _coefficients(th2: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3 with their Taylor series near zero."""
    small = th2 < _SMALL
    safe = _safe(th2, small)
    th = ca.sqrt(safe)
    a = ca.if_else(small, 1 - th2 / 6, ca.sin(th) / th)
    b = ca.if_else(small, 0.5 - th2 / 24, 2 * ca.sin(th / 2) ** 2 / safe)  # no 1 - cos cancellation
    c = ca.if_else(small, 1.0 / 6 - th2 / 120, (th - ca.sin(th)) / (safe * th))
    return a, b, c


def exp_so3(w: ca.SX) -> ca.SX:
    a, b, _ = _coefficients(ca.sumsqr(w))
    W = ca.skew(w)
    return ca.SX.eye(3) + a * W + b * ca.mtimes(W, W)


_NEAR_PI = -0.99  # cos(theta) below which the axis comes from R's symmetric part (> 171.9°)


def log_so3(R: ca.SX) -> ca.SX:
    v = ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    s2 = ca.sumsqr(v) / 4  # sin(theta)^2
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1) / 2
    # theta / (2 sin theta), with sin^2 standing in for theta^2 in the series; sin is small
    # near pi too, where the series would be wrong: only near identity (cos > 0) take it
    small = ca.logic_and(s2 < _SMALL, c > 0)
    near_pi = c < _NEAR_PI
    s = ca.sqrt(_safe(s2, small))
    th = ca.atan2(s, c)  # both branches' angle (at exactly pi s = 0: its derivative is not finite)
    scale = ca.if_else(small, 0.5 + s2 / 12, th / (2 * _safe(s, near_pi)))
    # near pi, v = 2 sin(theta) n loses the axis n; (R + R^T) / 2 - cos(theta) I = (1 - cos) n n^T
    # keeps it: its column with the largest diagonal is (1 - cos) n_k n, signed as v
    B = (R + R.T) / 2 - c * ca.SX.eye(3)
    d0, d1, d2 = B[0, 0], B[1, 1], B[2, 2]
    first, second = ca.logic_and(d0 >= d1, d0 >= d2), d1 >= d2
    col = ca.if_else(first, B[:, 0], ca.if_else(second, B[:, 1], B[:, 2]))
    dk = ca.if_else(first, d0, ca.if_else(second, d1, d2))
    n = col / ca.sqrt(_safe(dk * (1 - c), ca.logic_not(near_pi)))
    sign = ca.if_else(ca.dot(n, v) < 0, -1.0, 1.0)
    return ca.if_else(near_pi, sign * th * n, scale * v)


def _v_inverse_so3(w: ca.SX) -> ca.SX:
    th2 = ca.sumsqr(w)
    small = th2 < _SMALL
    safe = _safe(th2, small)
    th = ca.sqrt(safe)
    W = ca.skew(w)
    k = ca.if_else(small, 1.0 / 12 + th2 / 720, 1 / safe - (1 + ca.cos(th)) / (2 * th * ca.sin(th)))
    return ca.SX.eye(3) - 0.5 * W + k * ca.mtimes(W, W)


def exp_se3(xi: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(R, t) of Exp([w, v])."""
    w, v = xi[0:3], xi[3:6]
    a, b, c = _coefficients(ca.sumsqr(w))
    W = ca.skew(w)
    WW = ca.mtimes(W, W)
    R = ca.SX.eye(3) + a * W + b * WW
    V = ca.SX.eye(3) + b * W + c * WW
    return R, ca.mtimes(V, v)


def log_se3(R: ca.SX, t: ca.SX) -> ca.SX:
    w = log_so3(R)
    return ca.vertcat(w, ca.mtimes(_v_inverse_so3(w), t))


def _v_se2(w: ca.SX) -> ca.SX:
    th2 = w * w
    a, b, _ = _coefficients(th2)
    return ca.vertcat(ca.horzcat(a, -b * w), ca.horzcat(b * w, a))


def exp_se2(xi: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(theta, t) of Exp([vx, vy, w])."""
    w = xi[2]
    return w, ca.mtimes(_v_se2(w), xi[0:2])


def log_se2(theta: ca.SX, t: ca.SX) -> ca.SX:
    w = ca.atan2(ca.sin(theta), ca.cos(theta))
    a, b, _ = _coefficients(w * w)
    # V = [[a, -b w], [b w, a]] is a scaled rotation: its inverse is its transpose / det
    Vinv = ca.vertcat(ca.horzcat(a, b * w), ca.horzcat(-b * w, a)) / (a * a + b * b * w * w)
    return ca.vertcat(ca.mtimes(Vinv, t), w)
