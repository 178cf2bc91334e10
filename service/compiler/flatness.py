"""Differential flatness of the multirotor presets, written once: the attitude whose body z is
along the specific thrust a + g e3 with the path's heading held, and the feed-forward between
two such attitudes (the body rate Log(R_k^T R_k+1) / dt and the thrust or body acceleration
that the velocity change needs). service/reference.py evaluates it as generated kernels of the
problem's library for a solve's window (`window_functions`, Program adds them), and in CasADi's
virtual machine for any other window and the baselines (`numeric`)."""

from __future__ import annotations

from functools import cache

import casadi as ca

from schemas.problem import Problem
from service.compiler.lie import log_so3

FLAT_PRESETS = ("quadrotor", "universal")
# 1 - cos of a rotation this close to pi: its Log's axis is ill-conditioned in the closed form
# (lie.log_so3), so those steps are redone numerically (service.rotations.log_so3_n)
NEAR_PI = -0.99


def flat(problem: Problem) -> bool:
    """The problem's preset takes its attitude and thrust references from flatness."""
    return problem.preset in FLAT_PRESETS


def attitude(f: ca.SX, cos_yaw: ca.SX, sin_yaw: ca.SX) -> ca.SX:
    """The rotation whose body z is along f with heading yaw: y_b = z_b x [cos, sin, 0] and
    x_b = y_b x z_b, each normalised (a 1e-6 / 1e-9 floor for a zero f or a vertical heading)."""
    zb = f / ca.fmax(ca.norm_2(f), 1e-6)
    yb = ca.vertcat(-zb[2] * sin_yaw, zb[2] * cos_yaw, zb[0] * sin_yaw - zb[1] * cos_yaw)
    yb = yb / ca.fmax(ca.norm_2(yb), 1e-9)
    xb = ca.cross(yb, zb)
    return ca.horzcat(xb, yb, zb)


def _data(R: ca.SX) -> ca.SX:
    """A rotation as SO3's kernel data: its entries column by column."""
    return ca.reshape(R, 9, 1)


def _matrix(d: ca.SX) -> ca.SX:
    return ca.reshape(d, 3, 3)


@cache
def _column() -> ca.Function:
    """(acc, yaw, g) -> the attitude's data, acc the path's acceleration (drag included)."""
    acc, yaw, g = ca.SX.sym("acc", 3), ca.SX.sym("yaw"), ca.SX.sym("g")
    R = attitude(acc + ca.vertcat(0, 0, g), ca.cos(yaw), ca.sin(yaw))
    return ca.Function("flat_attitude", [acc, yaw, g], [_data(R)])


@cache
def _pair(kind: str) -> ca.Function:
    """(R_k, R_k+1, v_k, v_k+1, dt, g, drag, mass) -> (u_k, near pi): the body rate that turns
    R_k into R_k+1 in dt, then the quadrotor's thrust along R_k's z or the universal preset's
    body acceleration, for the velocity change plus gravity and the drag at v_k."""
    R0, R1 = ca.SX.sym("R0", 9), ca.SX.sym("R1", 9)
    v0, v1 = ca.SX.sym("v0", 3), ca.SX.sym("v1", 3)
    dt, g, mass = ca.SX.sym("dt"), ca.SX.sym("g"), ca.SX.sym("mass")
    drag = ca.SX.sym("drag", 3)
    A, B = _matrix(R0), _matrix(R1)
    rel = ca.mtimes(A.T, B)
    omega = log_so3(rel) / dt
    acc = (v1 - v0) / dt + drag * v0 / mass + ca.vertcat(0, 0, g)
    if kind == "quadrotor":
        rest = mass * ca.dot(acc, A[:, 2])
    else:
        rest = ca.mtimes(A.T, acc)
    near = ca.if_else((ca.trace(rel) - 1) / 2 < NEAR_PI, 1.0, 0.0)
    return ca.Function(
        f"flat_feedforward_{kind}",
        [R0, R1, v0, v1, dt, g, drag, mass],
        [ca.vertcat(omega, rest), near],
    )


def attitude_window(n: int, name: str) -> ca.Function:
    """`name`: (acc 3 x n, yaw, g) -> the n attitudes' data, 9 x n."""
    acc = ca.MX.sym("acc", 3, n)
    yaw, g = ca.MX.sym("yaw"), ca.MX.sym("g")
    R = _column().map(n)(acc, ca.repmat(yaw, 1, n), ca.repmat(g, 1, n))
    return ca.Function(name, [acc, yaw, g], [R])


def feedforward_window(n: int, kind: str, name: str) -> ca.Function:
    """`name`: (attitudes 9 x n, velocities 3 x n, dt, g, drag, mass) -> the n - 1 controls
    between them and their near-pi flags (n >= 2)."""
    Rs, V = ca.MX.sym("R", 9, n), ca.MX.sym("v", 3, n)
    dt, g = ca.MX.sym("dt"), ca.MX.sym("g")
    mass, drag = ca.MX.sym("mass"), ca.MX.sym("drag", 3)
    m = n - 1
    U, near = _pair(kind).map(m)(
        Rs[:, :m], Rs[:, 1:], V[:, :m], V[:, 1:],
        ca.repmat(dt, 1, m), ca.repmat(g, 1, m), ca.repmat(drag, 1, m), ca.repmat(mass, 1, m),
    )  # fmt: skip
    return ca.Function(name, [Rs, V, dt, g, drag, mass], [U, near])


def control_size(kind: str) -> int:
    """How many numbers the feed-forward control of a `kind` preset has."""
    return _pair(kind).numel_out(0)


def window_functions(n: int, kind: str, prefix: str) -> list[ca.Function]:
    """A window of n points as kernels: `<prefix>_flat_attitude` (attitude_window) and, with
    two points or more, `<prefix>_flat_feedforward` (feedforward_window)."""
    out = [attitude_window(n, f"{prefix}_flat_attitude")]
    if n >= 2:
        out.append(feedforward_window(n, kind, f"{prefix}_flat_feedforward"))
    return out


@cache
def numeric_attitudes(n: int) -> ca.Function:
    """attitude_window for CasADi's virtual machine (windows no kernel was built for)."""
    return attitude_window(n, "vm_flat_attitude")


@cache
def numeric_feedforward(n: int, kind: str) -> ca.Function:
    """feedforward_window for CasADi's virtual machine (n >= 2)."""
    return feedforward_window(n, kind, "vm_flat_feedforward")
