"""Vectorised evaluation of every Python-side factor of a compiled graph in one numpy pass.

A `CustomFactor` callback costs 30-60 µs when each one does its own small-matrix numpy work, and
gtsam calls ~60 of them per linearisation. The solver instead reads all variables once, computes
every residual and Jacobian for a factor family as stacked arrays, and *arms* the cache; while
armed, the callbacks only hand out their row. The solver arms it exactly around its own
`graph.linearize(values)` / error calls for the same `values`, so the cache always matches; any
other caller (tests, gtsam internals) finds it disarmed and gets the direct per-factor math,
which the Jacobian tests check numerically and a test checks equal to the batch.
"""

from __future__ import annotations

import gtsam
import numpy as np

_EYE = np.eye(3)


def hat_n(w: np.ndarray) -> np.ndarray:
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def log_so3_n(R: np.ndarray) -> np.ndarray:
    c = np.clip(0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0), -1.0, 1.0)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    th = np.arccos(c)
    s = np.sin(th)
    small = th < 1e-4
    scale = np.where(small, 0.5 + th * th / 12.0, 0.5 * th / np.where(small, 1.0, s))
    out = scale[:, None] * v
    near_pi = c < -0.99
    for i in np.nonzero(near_pi)[0]:  # rare: gtsam's robust branch
        out[i] = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(R[i])))
    return out


def right_jacobian_inv_n(w: np.ndarray) -> np.ndarray:
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    W = hat_n(w)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    coef = np.where(
        small,
        1.0 / 12.0 + th2 / 720.0,
        1.0 / np.where(small, 1.0, th2) - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)),
    )
    return _EYE + 0.5 * W + coef[:, None, None] * (W @ W)


def mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", A, x)


def callback(direct, cache: tuple | None):
    """The CustomFactor callback: while the batch is armed, hand out the cached row; otherwise
    compute directly. `cache` is (Batch, family, row) or None for an unbatched factor."""
    if cache is None:
        return direct
    batch, family, row = cache

    def error(this, values: gtsam.Values, H: list | None) -> np.ndarray:
        if batch.armed:
            if H is not None:
                family.fill(row, H)
            return family.error_of(row)
        return direct(this, values, H)

    return error


class Snapshot:
    """Each variable kind read out of a Values once per evaluation, as stacked arrays."""

    def __init__(self, state_keys: list[dict[str, int]], control_keys: list[int]):
        self.state_keys, self.control_keys = state_keys, control_keys
        self.values: gtsam.Values | None = None
        self.cache: dict[str, np.ndarray] = {}

    def reset(self, values: gtsam.Values) -> None:
        self.values = values
        self.cache = {}

    def get(self, name: str) -> np.ndarray:
        arr = self.cache.get(name)
        if arr is None:
            vals = self.values
            if name == "u":
                arr = np.array([vals.atVector(k) for k in self.control_keys])
            elif name == "R":
                arr = np.array([vals.atRot3(k["R"]).matrix() for k in self.state_keys])
            else:
                arr = np.array([vals.atVector(k[name]) for k in self.state_keys])
            self.cache[name] = arr
        return arr


class Batch:
    """Armed flag plus the per-family caches of one compiled graph."""

    def __init__(self, state_keys: list[dict[str, int]] | None = None, control_keys=None):
        self.armed = False
        self.families: list[object] = []
        self.snapshot = Snapshot(state_keys or [], control_keys or [])

    def add(self, family: object) -> object:
        self.families.append(family)
        return family

    def prepare(self, values: gtsam.Values, jacobians: bool) -> None:
        self.snapshot.reset(values)
        for fam in self.families:
            fam.evaluate(self.snapshot, jacobians)  # type: ignore[attr-defined]
        self.snapshot.reset(None)  # type: ignore[arg-type]
        self.armed = True

    def disarm(self) -> None:
        self.armed = False


class DynamicsFamily:
    """Eq. (10) for every step of a rigid-body model (constant body-accel Jacobians)."""

    def __init__(self, model: object, keys: list[dict[str, int]], ukeys: list[int], dt: float):
        self.model, self.keys, self.ukeys, self.dt = model, keys, ukeys, dt
        self.err = np.zeros((0, 9))
        self.J: list[np.ndarray] = []

    def evaluate(self, snap: Snapshot, jacobians: bool) -> None:
        model, dt = self.model, self.dt
        n = len(self.ukeys)
        R, p, v, u = snap.get("R"), snap.get("p"), snap.get("v"), snap.get("u")
        R0, R1, p0, p1, v0, v1 = R[:n], R[1:], p[:n], p[1:], v[:n], v[1:]
        Rt = R0.transpose(0, 2, 1)
        b = mv(Rt, v0)
        a = model.body_accel_n(u, b)  # type: ignore[attr-defined]
        h2 = 0.5 * dt * dt
        ge3 = model.ge3  # type: ignore[attr-defined]
        dp = mv(Rt, p1 - p0 - v0 * dt + ge3 * h2)
        dv = mv(Rt, v1 - v0 + ge3 * dt)
        dR = Rt @ R1
        theta = log_so3_n(dR)
        err = np.empty((n, 9))
        err[:, 0:3] = dp - h2 * a
        err[:, 3:6] = theta - u[:, :3] * dt
        err[:, 6:9] = dv - dt * a
        self.err = err
        if not jacobians:
            return
        Aa = model.body_accel_db(None, None)  # type: ignore[attr-defined]
        Au = model.body_accel_du(None, None)  # type: ignore[attr-defined]
        m = u.shape[1]
        AaHb = Aa @ hat_n(b)
        AaRt = Aa @ Rt
        Jri = right_jacobian_inv_n(theta)
        JR0 = np.zeros((n, 9, 3))
        JR0[:, 0:3] = hat_n(dp) - h2 * AaHb
        JR0[:, 3:6] = -Jri @ dR.transpose(0, 2, 1)
        JR0[:, 6:9] = hat_n(dv) - dt * AaHb
        Jp0 = np.zeros((n, 9, 3))
        Jp0[:, 0:3] = -Rt
        Jv0 = np.zeros((n, 9, 3))
        Jv0[:, 0:3] = -dt * Rt - h2 * AaRt
        Jv0[:, 6:9] = -Rt - dt * AaRt
        Ju = np.zeros((n, 9, m))
        Ju[:, 0:3] = -h2 * Au
        Ju[:, 3:6, 0:3] = -dt * _EYE
        Ju[:, 6:9] = -dt * Au
        JR1 = np.zeros((n, 9, 3))
        JR1[:, 3:6] = Jri
        Jp1 = np.zeros((n, 9, 3))
        Jp1[:, 0:3] = Rt
        Jv1 = np.zeros((n, 9, 3))
        Jv1[:, 6:9] = Rt
        self.J = [JR0, Jp0, Jv0, Ju, JR1, Jp1, Jv1]

    def fill(self, row: int, H: list) -> None:
        for i, J in enumerate(self.J):
            H[i] = J[row]

    def error_of(self, row: int) -> np.ndarray:
        return self.err[row]


class BarrierRows:
    """Stacked obstacle CBF rows (cbf or vcbf): one row per (obstacle, step)."""

    def __init__(self, vcbf: bool, model: object | None):
        self.vcbf = vcbf
        self.model = model
        self.rows: list[tuple[int, object, float, float, bool]] = []
        self.err = np.zeros(0)
        self.J: list[np.ndarray] = []
        self.steps = np.zeros(0, dtype=int)
        self._stacked = False

    def add_row(self, step: int, slot, alpha: float, gamma: float, cylinder: bool) -> int:
        self.rows.append((step, slot, alpha, gamma, cylinder))
        self._stacked = False
        return len(self.rows) - 1

    def _stack(self) -> None:
        self.steps = np.array([r[0] for r in self.rows], dtype=int)
        self.alpha = np.array([r[2] for r in self.rows])
        self.gamma = np.array([r[3] for r in self.rows])
        self.mask = np.array([[1.0, 1.0, 0.0] if r[4] else [1.0, 1.0, 1.0] for r in self.rows])
        self._stacked = True

    def evaluate(self, snap: Snapshot, jacobians: bool) -> None:
        if not self.rows:
            return
        if not self._stacked:
            self._stack()
        ks = self.steps
        p = snap.get("p")[ks]
        v = snap.get("v")[ks]
        slots = [r[1] for r in self.rows]
        c = np.array([s.center for s in slots])
        vo = np.array([s.velocity for s in slots])
        ds = np.array([s.d_safe for s in slots])
        alpha, gamma, mask = self.alpha, self.gamma, self.mask
        q = (p - c) * mask
        w = (v - vo) * mask
        d = np.maximum(np.linalg.norm(q, axis=1), 1e-6)
        d3 = d**3
        n = q / d[:, None]
        s = np.einsum("ni,ni->n", n, w)
        if not self.vcbf:
            qw = s * d
            f = alpha * (1.0 / ds - 1.0 / d) + qw / d3
            active = f < 0.0
            self.err = np.where(active, -f, 0.0)[:, None]
            if jacobians:
                gq = (
                    (alpha / d3)[:, None] * q
                    + w / d3[:, None]
                    - (3.0 * qw / (d3 * d * d))[:, None] * q
                )
                gw = q / d3[:, None]
                on = active[:, None]
                self.J = [
                    np.where(on, -gq * mask, 0.0)[:, None, :],
                    np.where(on, -gw * mask, 0.0)[:, None, :],
                ]
            return
        R = snap.get("R")[ks]
        u = snap.get("u")[ks]
        model = self.model
        b = np.einsum("nji,nj->ni", R, v)
        ab = model.body_accel_n(u, b)  # type: ignore[union-attr]
        aw = (mv(R, ab) - model.ge3) * mask  # type: ignore[union-attr]
        ww = np.einsum("ni,ni->n", w, w)
        na = np.einsum("ni,ni->n", n, aw)
        h = 1.0 / ds - 1.0 / d + gamma * s
        hdot = s / d**2 + gamma * (ww - s * s) / d + gamma * na
        f = hdot + alpha * h
        active = f < 0.0
        self.err = np.where(active, -f, 0.0)[:, None]
        if not jacobians:
            return
        wt = w - s[:, None] * n
        col = lambda x: x[:, None]  # noqa: E731
        gq = (
            col(alpha / d3) * q
            + col(alpha * gamma / d) * wt
            + w / col(d3)
            - col(3.0 * s / (d3 * d)) * q
            - col(gamma) * (col(2.0 * s / d**2) * wt + col((ww - s * s) / d3) * q)
            + col(gamma / d) * (aw - col(na) * n)
        ) * mask
        gw = (col(alpha * gamma) * n + q / col(d3) + col(2.0 * gamma / d) * wt) * mask
        ga = col(gamma) * n * mask
        Aa = model.body_accel_db(None, None)  # type: ignore[union-attr]
        Au = model.body_accel_du(None, None)  # type: ignore[union-attr]
        JaR = -R @ hat_n(ab) + R @ Aa @ hat_n(b)
        Jav = R @ Aa @ R.transpose(0, 2, 1)
        Jau = R @ Au
        on = col(active)
        self.J = [
            np.where(on, -np.einsum("ni,nij->nj", ga, JaR), 0.0)[:, None, :],
            np.where(on, -gq, 0.0)[:, None, :],
            np.where(on, -(gw + np.einsum("ni,nij->nj", ga, Jav)), 0.0)[:, None, :],
            np.where(on, -np.einsum("ni,nij->nj", ga, Jau), 0.0)[:, None, :],
        ]

    def fill(self, rows: slice, H: list) -> None:
        """One factor holds the contiguous rows of every obstacle at its step."""
        for i, J in enumerate(self.J):
            H[i] = J[rows, 0, :]

    def error_of(self, rows: slice) -> np.ndarray:
        return self.err[rows, 0]


class BoundsRows:
    """Eq. (12) for every control step."""

    def __init__(self, ukeys: list[int], lo: np.ndarray, hi: np.ndarray):
        self.ukeys, self.lo, self.hi = ukeys, lo, hi
        self.err = np.zeros((0, lo.shape[0]))
        self.J: np.ndarray = np.zeros((0,))

    def evaluate(self, snap: Snapshot, jacobians: bool) -> None:
        u = snap.get("u")
        over = u - self.hi
        under = self.lo - u
        self.err = np.maximum(over, 0.0) + np.maximum(under, 0.0)
        if jacobians:
            sign = (over > 0.0).astype(float) - (under > 0.0).astype(float)
            self.J = sign[:, :, None] * np.eye(self.lo.shape[0])[None]

    def fill(self, row: int, H: list) -> None:
        H[0] = self.J[row]

    def error_of(self, row: int) -> np.ndarray:
        return self.err[row]
