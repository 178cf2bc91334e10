"""Every manifold of the registry against gtsam, its symbolic half against its numeric half, and
lie.py's Exp/Log near the identity, at moderate angles and near pi (as jaxlie's tests run every
test over every group)."""

from __future__ import annotations

import threading

import casadi as ca
import gtsam
import numpy as np
import pytest

from service.compiler import lie
from service.manifolds import exp_so3, exp_so3_n, log_so3, log_so3_n, manifold
from service.manifolds.generated import BATCH
from tests.unit.jacobian_harness import (
    MANIFOLDS,
    gtsam_local,
    gtsam_retract,
    point_distance,
    random_point,
    random_tangent,
)

TRIALS = 8
ATOL = 1e-12


def _cases(name: str, seed: int = 0, scale: float = 1.0):
    """(manifold, x, y, δ) draws; δ's rotation part below pi so Log(Exp(δ)) = δ."""
    m = manifold(name)
    rng = np.random.default_rng(seed)
    for _ in range(TRIALS):
        x, y = random_point(m, rng, 2.0), random_point(m, rng, 2.0)
        delta = random_tangent(m, rng, scale)
        if m.name in ("SO2", "SE2", "SO3", "SE3"):
            rot = {"SO2": slice(0, 1), "SE2": slice(2, 3)}.get(m.name, slice(0, 3))
            n = np.linalg.norm(delta[rot])
            if n > 3.0:
                delta[rot] *= 3.0 / n
        yield m, x, y, delta


def _fn(*args):
    """A casadi Function of SX inputs -> numpy outputs."""
    ins, out = args[:-1], args[-1]
    f = ca.Function("f", list(ins), [out])
    return lambda *vals: np.asarray(f(*vals)).ravel()


# ----------------------------------------------------------------------- numeric vs gtsam
@pytest.mark.parametrize("name", MANIFOLDS)
def test_retract_is_gtsams(name: str) -> None:
    for m, x, _, delta in _cases(name):
        got = m.retract(x, delta)
        assert point_distance(m, got, gtsam_retract(m, x, delta)) < ATOL
        g = m.gtsam.value(x)
        if hasattr(g, "retract"):  # the group's own method too (Vector has none)
            assert point_distance(m, got, m.gtsam.point(g.retract(delta))) < ATOL


@pytest.mark.parametrize("name", MANIFOLDS)
def test_local_is_gtsams_local_coordinates(name: str) -> None:
    for m, x, y, _ in _cases(name, seed=1):
        want = gtsam_local(m, x, y)
        np.testing.assert_allclose(m.local(x, y), want, rtol=1e-10, atol=1e-10)
        g = m.gtsam.value(x)
        if hasattr(g, "localCoordinates"):
            np.testing.assert_allclose(want, g.localCoordinates(m.gtsam.value(y)), atol=1e-12)


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1.0])
@pytest.mark.parametrize("name", MANIFOLDS)
def test_local_inverts_retract(name: str, scale: float) -> None:
    for m, x, _, delta in _cases(name, seed=2, scale=scale):
        np.testing.assert_allclose(
            m.local(x, m.retract(x, delta)), delta, rtol=1e-8, atol=1e-12 * max(1.0, scale)
        )


@pytest.mark.parametrize("name", MANIFOLDS)
def test_wire_round_trip(name: str) -> None:
    for m, x, _, _ in _cases(name, seed=3):
        w = m.codec.encode(x)
        assert len(w) == m.wire and all(isinstance(v, float) for v in w)
        m.spec.check_wire(w)
        assert point_distance(m, m.codec.decode(w), x) < ATOL
        np.testing.assert_allclose(m.codec.encode(m.codec.decode(w)), w, atol=ATOL)
        if m.spec.quaternion:  # q and -q are one rotation; the wire form has w >= 0
            assert w[0] >= 0.0
            flipped = [-v for v in w[:4]] + list(w[4:])
            assert point_distance(m, m.codec.decode(flipped), x) < ATOL


@pytest.mark.parametrize("name", MANIFOLDS)
def test_data_and_gtsam_round_trips(name: str) -> None:
    keys = list(range(TRIALS))
    values = gtsam.Values()
    points = []
    for key, (m, x, _, _) in zip(keys, _cases(name, seed=4), strict=True):
        d = m.to_data(x)
        assert d.shape == (m.data,)
        assert point_distance(m, m.from_data(d), x) == 0.0
        values.insert(key, m.gtsam.value(x))
        assert point_distance(m, m.gtsam.point(m.gtsam.at(values, key)), x) < ATOL
        points.append(x)
    out = np.zeros((m.data, len(keys)), order="F")
    m.gtsam.read(values, keys, out)  # what the kernel's column buffers receive
    for j, x in enumerate(points):
        np.testing.assert_allclose(out[:, j], m.to_data(x), atol=ATOL)
    assert point_distance(m, m.gtsam.point(m.gtsam.value(m.identity())), m.identity()) == 0.0
    np.testing.assert_allclose(m.local(m.identity(), m.identity()), np.zeros(m.dim), atol=0)


@pytest.mark.parametrize("name", MANIFOLDS)
def test_prior_error_is_half_the_whitened_local_squared(name: str) -> None:
    sigma = 0.3
    noise = gtsam.noiseModel.Isotropic.Sigma(manifold(name).dim, sigma)
    for m, x, _, delta in _cases(name, seed=5, scale=0.5):
        prior = m.gtsam.prior(7, x, noise)
        values = gtsam.Values()
        values.insert(7, m.gtsam.value(x))
        assert prior.error(values) == pytest.approx(0.0, abs=1e-20)
        values.update(7, m.gtsam.value(m.retract(x, delta)))
        assert prior.error(values) == pytest.approx(0.5 * delta @ delta / sigma**2, rel=1e-9)


# --------------------------------------------------------------------- symbolic vs numeric
@pytest.mark.parametrize("name", MANIFOLDS)
def test_symbolic_retract_and_local_equal_the_numeric_ones(name: str) -> None:
    m = manifold(name)
    da, db = ca.SX.sym("a", m.data), ca.SX.sym("b", m.data)
    delta = ca.SX.sym("delta", m.dim)
    # the generated retraction's per-step expression (Program's gm_retract)
    retract = _fn(da, delta, m.sym_retract_data(da, delta))
    local = _fn(da, db, m.sym_local(m.value(da), m.value(db)))
    identity = _fn(da, m.sym_data(m.value(da)))
    for scale in (1e-9, 1e-5, 1.0):
        for m, x, y, dx in _cases(name, seed=6, scale=scale):
            np.testing.assert_array_equal(identity(m.to_data(x)), m.to_data(x))
            got = m.from_data(retract(m.to_data(x), dx))
            assert point_distance(m, got, m.retract(x, dx)) < ATOL
            # the column itself as gtsam keeps it (angles wrapped into (-pi, pi])
            np.testing.assert_allclose(
                retract(m.to_data(x), dx), m.to_data(m.retract(x, dx)), rtol=0, atol=1e-12
            )
            np.testing.assert_allclose(
                local(m.to_data(x), m.to_data(y)), m.local(x, y), rtol=1e-9, atol=1e-10
            )
            np.testing.assert_allclose(
                local(m.to_data(x), m.to_data(m.retract(x, dx))),
                dx,
                rtol=1e-8,
                atol=1e-12 * max(1.0, scale),
            )


def test_generated_se2_retraction_at_small_angles() -> None:
    """Pose2's Exp near w = 0, on both sides of gtsam's series switch (|w| < 1e-10) and past
    ±pi: the generated retraction is the exact one to 1e-15, x ⊕ (V(w) v, w) with V's entries
    sin(w)/w and (1 - cos w)/w in cancellation-free form. gtsam's own Pose2 retraction forms
    (v⊥ - R(w) v⊥)/w, which loses digits for 1e-10 <= |w| <= 1e-8 (measured here: errors up
    to 1.5e-7): it is held to 1e-6 only."""
    m = manifold("SE2")
    d, delta = ca.SX.sym("d", 3), ca.SX.sym("delta", 3)
    retract = _fn(d, delta, m.sym_retract_data(d, delta))
    rng = np.random.default_rng(3)
    for w in (0.0, 1e-12, 1e-10, 1e-8, 1e-4, 0.5, -2.9):
        for _ in range(4):
            x = np.array([*rng.normal(size=2), rng.uniform(-4.0, 4.0)])
            dx = np.array([*(0.3 * rng.normal(size=2)), w])
            a = np.sinc(w / np.pi)  # sin(w)/w
            b = 2.0 * np.sin(w / 2) ** 2 / w if w else 0.0  # (1 - cos w)/w
            local = np.array([a * dx[0] - b * dx[1], b * dx[0] + a * dx[1]])
            c, s = np.cos(x[2]), np.sin(x[2])
            th = np.arctan2(np.sin(x[2] + w), np.cos(x[2] + w))
            exact = [x[0] + c * local[0] - s * local[1], x[1] + s * local[0] + c * local[1], th]
            got = retract(x, dx)
            np.testing.assert_allclose(got, exact, rtol=0, atol=1e-15)
            P = gtsam.Pose2(*x).retract(dx)
            np.testing.assert_allclose(got, [P.x(), P.y(), P.theta()], rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", MANIFOLDS)
def test_chart_has_the_derivative_of_the_exact_retraction(name: str) -> None:
    """d column(X ⊞ δ)/dδ at 0: first-order chart == exact sym_retract == numeric retract."""
    m = manifold(name)
    d = ca.SX.sym("d", m.data)
    delta = ca.SX.sym("delta", m.dim)
    zero = ca.DM.zeros(m.dim)
    chart = m.sym_data(m.chart(d, delta))
    exact = m.sym_data(m.sym_retract(m.value(d), delta))
    at0 = ca.Function("at0", [d], [ca.substitute(chart, delta, zero)])
    jc = ca.Function("jc", [d], [ca.substitute(ca.jacobian(chart, delta), delta, zero)])
    je = ca.Function("je", [d], [ca.substitute(ca.jacobian(exact, delta), delta, zero)])
    h = 1e-6
    for m, x, _, _ in _cases(name, seed=7):
        col = m.to_data(x)
        np.testing.assert_allclose(np.asarray(at0(col)).ravel(), col, atol=ATOL)
        Jc, Je = np.asarray(jc(col)), np.asarray(je(col))
        np.testing.assert_allclose(Jc, Je, atol=1e-12)
        numeric = np.column_stack(
            [
                (m.to_data(m.retract(x, h * e)) - m.to_data(m.retract(x, -h * e))) / (2 * h)
                for e in np.eye(m.dim)
            ]
        )
        np.testing.assert_allclose(Jc, numeric, atol=1e-8)


# ------------------------------------------------------------------------------- lie.py
_w = ca.SX.sym("w", 3)
_xi6 = ca.SX.sym("xi", 6)
_xi3 = ca.SX.sym("xi", 3)
_R = ca.SX.sym("R", 3, 3)
_t3 = ca.SX.sym("t", 3)
_th = ca.SX.sym("th")
_t2 = ca.SX.sym("t", 2)
EXP_SO3 = ca.Function("exp_so3", [_w], [lie.exp_so3(_w)])
LOG_SO3 = ca.Function("log_so3", [_R], [lie.log_so3(_R)])
EXP_SE3 = ca.Function("exp_se3", [_xi6], list(lie.exp_se3(_xi6)))
LOG_SE3 = ca.Function("log_se3", [_R, _t3], [lie.log_se3(_R, _t3)])
EXP_SE2 = ca.Function("exp_se2", [_xi3], list(lie.exp_se2(_xi3)))
LOG_SE2 = ca.Function("log_se2", [_th, _t2], [lie.log_se2(_th, _t2)])

ANGLES = [1e-9, 1e-5, 1e-4 * (1 - 1e-9), 1e-4 * (1 + 1e-9), 0.3, 1.5, 2.5, np.pi - 1e-3]


def _direction(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=n)
    return a / np.linalg.norm(a)


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


@pytest.mark.parametrize("angle", ANGLES)
def test_so3_exp_log(angle: float) -> None:
    rng = np.random.default_rng(8)
    for _ in range(4):
        w = angle * _direction(rng, 3)
        R = _np(EXP_SO3(w))
        np.testing.assert_allclose(R, gtsam.Rot3.Expmap(w).matrix(), atol=1e-15)
        # Log(Exp(w)) = w: relative to |w| near the identity, to ~1e-16/sin(angle) near pi
        tol = 1e-9 * angle if angle < 1 else 1e-12 / np.sin(angle)
        np.testing.assert_allclose(_np(LOG_SO3(R)).ravel(), w, atol=tol)
        np.testing.assert_allclose(_np(EXP_SO3(_np(LOG_SO3(R)).ravel())), R, atol=1e-14)


@pytest.mark.parametrize("angle", ANGLES)
def test_se3_exp_log(angle: float) -> None:
    rng = np.random.default_rng(9)
    for _ in range(4):
        xi = np.concatenate([angle * _direction(rng, 3), rng.normal(size=3)])
        R, t = (_np(a) for a in EXP_SE3(xi))
        P = gtsam.Pose3.Expmap(xi)
        np.testing.assert_allclose(R, P.rotation().matrix(), atol=1e-15)
        np.testing.assert_allclose(t.ravel(), P.translation(), atol=1e-14)
        tol = 1e-9 if angle < 1 else 1e-11 / np.sin(angle)
        np.testing.assert_allclose(_np(LOG_SE3(R, t)).ravel(), xi, atol=tol)
        # gtsam's own Pose3.Logmap is the less accurate of the two near pi (5e-8 off at pi - 1e-3)
        gtol = tol if angle < 3 else 1e-6
        np.testing.assert_allclose(_np(LOG_SE3(R, t)).ravel(), gtsam.Pose3.Logmap(P), atol=gtol)


@pytest.mark.parametrize("angle", [*ANGLES, np.pi - 1e-9, -(np.pi - 1e-3)])
def test_se2_exp_log(angle: float) -> None:
    rng = np.random.default_rng(10)
    for _ in range(4):
        xi = np.array([*rng.normal(size=2), angle])
        th, t = (_np(a) for a in EXP_SE2(xi))
        P = gtsam.Pose2.Expmap(xi)
        assert th.item() == angle
        # just above the Taylor threshold (w^2 = 1e-8) (1 - cos w) / w^2 loses ~1e-8 of itself
        np.testing.assert_allclose(t.ravel(), _v_se2(angle) @ xi[:2], rtol=0, atol=1e-12)
        # gtsam's Pose2.Expmap divides by w: ~1e-16 |v| / |w| off at small w (4e-8 at w = 1e-9)
        gtol = 1e-12 if abs(angle) > 1e-4 else 1e-7
        np.testing.assert_allclose(t.ravel(), [P.x(), P.y()], atol=gtol)
        np.testing.assert_allclose(_np(LOG_SE2(th, t)).ravel(), xi, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(_np(LOG_SE2(th, t)).ravel(), gtsam.Pose2.Logmap(P), atol=gtol)


def _v_se2(w: float) -> np.ndarray:
    """V(w) of SE2's Exp, t = V v, with its series at small w (exact in double below 1e-3)."""
    if abs(w) < 1e-3:
        a, b = 1 - w * w / 6 + w**4 / 120, w / 2 - w**3 / 24 + w**5 / 720
    else:
        a, b = np.sin(w) / w, (1 - np.cos(w)) / w
    return np.array([[a, -b], [b, a]])


def test_exp_derivative_at_zero_is_the_generator() -> None:
    """The Taylor branch differentiates to hat(e_i) at w = 0 (no NaN from the other branch)."""
    J = ca.Function("J", [_w], [ca.jacobian(ca.reshape(lie.exp_so3(_w), 9, 1), _w)])
    got = _np(J(np.zeros(3)))
    want = np.column_stack([_hat(e).ravel(order="F") for e in np.eye(3)])
    np.testing.assert_array_equal(got, want)
    L = ca.Function("L", [_R], [ca.jacobian(lie.log_so3(_R), _R)])
    assert np.all(np.isfinite(_np(L(np.eye(3)))))


# Near pi the axis of Log(R) comes from R - R^T = 2 sin(theta) [axis]x, so it is only as good
# as 1e-16 / sin(theta); what must hold is Exp(Log(R)) == R and |Log(R)| == theta.
NEAR_PI = [
    np.pi - 1e-3,
    np.pi - 1e-5,
]


@pytest.mark.parametrize("angle", NEAR_PI)
def test_so3_log_near_pi_inverts_exp(angle: float) -> None:
    rng = np.random.default_rng(11)
    for _ in range(4):
        R = gtsam.Rot3.Expmap(angle * _direction(rng, 3)).matrix()
        w = _np(LOG_SO3(R)).ravel()
        assert np.linalg.norm(w) == pytest.approx(angle, abs=1e-9)
        np.testing.assert_allclose(_np(EXP_SO3(w)), R, atol=1e-9)


@pytest.mark.parametrize("angle", NEAR_PI)
def test_se3_log_near_pi_inverts_exp(angle: float) -> None:
    rng = np.random.default_rng(12)
    for _ in range(4):
        xi = np.concatenate([angle * _direction(rng, 3), rng.normal(size=3)])
        P = gtsam.Pose3.Expmap(xi)
        got = _np(LOG_SE3(P.rotation().matrix(), P.translation())).ravel()
        R, t = (_np(a) for a in EXP_SE3(got))
        np.testing.assert_allclose(R, P.rotation().matrix(), atol=1e-9)
        np.testing.assert_allclose(t.ravel(), P.translation(), atol=1e-6)


@pytest.mark.parametrize("angle", [*NEAR_PI, np.pi - 1e-9, np.pi])
def test_so3_log_near_pi_takes_the_axis_from_the_symmetric_part(angle: float) -> None:
    """The numeric Log (lie.py's, compiled) where R - R^T has lost the axis: Log(Exp(w)) = w
    to 1e-9 (at exactly pi, w or -w: one rotation), as gtsam's Rot3.Logmap."""
    rng = np.random.default_rng(13)
    for _ in range(8):
        w = angle * _direction(rng, 3)
        R = gtsam.Rot3.Expmap(w).matrix()
        got = log_so3(R)
        if angle == np.pi:
            w = w if np.dot(got, w) > 0 else -w
        np.testing.assert_allclose(got, w, atol=1e-9)
        ref = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(R)))
        assert min(np.linalg.norm(got - ref), np.linalg.norm(got + ref)) < 1e-8


def test_threads_each_have_their_own_numeric_kernels() -> None:
    """The generated paths' buffers are per thread: eight threads retracting and taking Logs at
    once get what one thread alone gets, bit for bit."""
    so3 = manifold("SO3")
    deltas = np.random.default_rng(14).normal(size=(8, 300, 3))

    def work(ds: np.ndarray) -> list[np.ndarray]:
        return [so3.local(np.eye(3), so3.retract(exp_so3(0.5 * d), d)) for d in ds]

    alone = [work(ds) for ds in deltas]
    together: list[list[np.ndarray] | None] = [None] * len(deltas)

    def run(i: int) -> None:
        together[i] = work(deltas[i])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(deltas))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30)
    for a, b in zip(alone, together, strict=True):
        assert b is not None and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_batched_paths_cut_long_inputs_into_batches() -> None:
    """exp_so3_n / log_so3_n over more columns than one call's batch: each is the single one."""
    w = np.random.default_rng(15).normal(size=(3 * BATCH + 5, 3))
    Rs = exp_so3_n(w)
    for wi, R in zip(w, Rs, strict=True):
        np.testing.assert_array_equal(R, exp_so3(wi))
    np.testing.assert_allclose(log_so3_n(Rs), [log_so3(R) for R in Rs], atol=0)


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def test_the_package_is_the_registry_with_one_module_per_group() -> None:
    """service.manifolds is a package (base, planar, spatial); every name others import from it
    still resolves, and the registry hands out each group's own type."""
    from service import manifolds
    from service.manifolds import planar, spatial

    assert isinstance(manifolds.manifold("SO2"), planar.SO2)
    assert isinstance(manifolds.manifold("SE2"), planar.SE2)
    assert isinstance(manifolds.manifold("SO3"), spatial.SO3)
    assert isinstance(manifolds.manifold("SE3"), spatial.SE3)
    r4 = manifold("R4")
    assert isinstance(r4, manifolds.Euclidean) and isinstance(r4, manifolds.Manifold)
    assert (r4.dim, r4.data) == (4, 4)
    assert manifold("SE3") is manifold("SE3")  # one instance per name
    # the wire form and the gtsam value are adapters apart from the group's math
    from service.manifolds import codecs, gtsam_forms

    for name in ("R4", "SO2", "SE2", "SO3", "SE3"):
        m = manifold(name)
        assert isinstance(m.codec, codecs.Codec) and isinstance(m.gtsam, gtsam_forms.GtsamForm)
        assert not any(hasattr(m, a) for a in ("to_gtsam", "from_wire", "to_wire", "prior"))
    assert isinstance(manifold("SO3").codec, codecs.QuaternionCodec)
    assert manifold("SE2").gtsam.kind == "Pose2" and manifold("R4").gtsam.kind == "Vector"
    # the group's wire form goes through the one rotation module: a quaternion round trip
    q = [0.5, 0.5, -0.5, 0.5]
    np.testing.assert_allclose(manifold("SO3").codec.encode(manifold("SO3").codec.decode(q)), q)
