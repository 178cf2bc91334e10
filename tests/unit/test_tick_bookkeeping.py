"""The per-tick bookkeeping's vectorised paths (service/report.py, the manifolds' column paths,
the reference's stacked window, the hinge plan's one-pass check) against the per-point,
per-factor computations they replace: the same numbers, to the bit where the operations are the
same ones."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from schemas.load import load_problem
from schemas.problem import Problem
from service.manifolds import exp_so3, exp_so3_n, log_so3, manifold
from service.manifolds.base import Manifold
from service.manifolds.codecs import Codec
from service.reference import FlatWindow, ReferenceTrajectory
from service.rotations import matrices_to_quats, quat_to_matrix
from service.solver import Solver

PROBLEMS = sorted(p.stem for p in Path("problems").glob("*.yaml"))


def _columns(m: Manifold, rng: np.random.Generator, n: int) -> np.ndarray:
    if m.name in ("SO3", "SE3"):
        R = exp_so3_n(rng.normal(size=(n, 3)) * 1.5).transpose(0, 2, 1).reshape(n, 9).T
        return np.vstack([R, rng.normal(size=(3, n))][: 1 + (m.name == "SE3")]).copy(order="F")
    data = rng.normal(size=(m.data, n))
    if m.name in ("SO2", "SE2"):
        data[-1] = rng.uniform(-4.0, 4.0, n)  # beyond ±pi too: gtsam wraps
    return data


@pytest.mark.parametrize("name", ["SO2", "SE2", "SO3", "SE3", "R3"])
def test_column_coordinates_are_the_per_point_log(name) -> None:
    m = manifold(name)
    data = _columns(m, np.random.default_rng(0), 400)  # 400: the batched path's 13 calls
    coords = m.coordinates(data)
    e = m.identity()
    for j in range(data.shape[1]):
        np.testing.assert_allclose(coords[j], m.local(e, m.from_data(data[:, j])), atol=1e-12)


@pytest.mark.parametrize("name", ["SO2", "SE2", "SO3", "SE3"])
def test_column_coordinates_are_gtsams_log(name) -> None:
    m = manifold(name)
    data = _columns(m, np.random.default_rng(1), 200)
    coords = m.coordinates(data)
    for j in range(data.shape[1]):
        want = m.gtsam.value(m.identity()).localCoordinates(m.gtsam.value(m.from_data(data[:, j])))
        np.testing.assert_allclose(coords[j], want, atol=1e-12)


def _shepperd_stacked(R: np.ndarray) -> np.ndarray:
    """The SO3 wire form's reference: every Shepperd candidate stacked for every point, the
    branch picked by the largest of 4w², 4x², 4y², 4z², unit norm, w >= 0 (what the wire
    form was before service.rotations.entries_to_quats gathered it)."""
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    # the largest of 4w^2, 4x^2, 4y^2, 4z^2 gives the best-conditioned branch (Shepperd)
    d = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    cand = np.stack(
        [
            np.stack(
                [1 + tr, R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]],
                1,
            ),
            np.stack(
                [
                    R[:, 2, 1] - R[:, 1, 2],
                    1 + 2 * R[:, 0, 0] - tr,
                    R[:, 0, 1] + R[:, 1, 0],
                    R[:, 0, 2] + R[:, 2, 0],
                ],
                1,
            ),
            np.stack(
                [
                    R[:, 0, 2] - R[:, 2, 0],
                    R[:, 0, 1] + R[:, 1, 0],
                    1 + 2 * R[:, 1, 1] - tr,
                    R[:, 1, 2] + R[:, 2, 1],
                ],
                1,
            ),
            np.stack(
                [
                    R[:, 1, 0] - R[:, 0, 1],
                    R[:, 0, 2] + R[:, 2, 0],
                    R[:, 1, 2] + R[:, 2, 1],
                    1 + 2 * R[:, 2, 2] - tr,
                ],
                1,
            ),
        ],
        axis=1,
    )
    q = cand[np.arange(R.shape[0]), np.argmax(d, axis=1)]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q


def test_so3_wire_forms_are_matrices_to_quats_to_the_bit() -> None:
    rng = np.random.default_rng(2)
    R = exp_so3_n(rng.normal(size=(300, 3)) * rng.uniform(0.0, 3.2, (300, 1)))
    # every Shepperd branch and its ties: the identity, half turns about each axis, a swap
    R[:4] = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    R[4] = [[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]
    m = manifold("SO3")
    want = _shepperd_stacked(R).tolist()
    assert matrices_to_quats(R).tolist() == want
    assert m.codec.encode_many(list(R)) == want
    assert m.codec.encode_many(R) == want
    assert m.codec.encode_columns(R.transpose(0, 2, 1).reshape(-1, 9).T.copy()) == want


@pytest.mark.parametrize("name", ["R1", "R3", "SO2", "SE2", "SO3", "SE3"])
def test_many_points_at_once_are_each_point_on_its_own(name: str) -> None:
    m = manifold(name)
    rng = np.random.default_rng(3)
    points = [m.retract(m.identity(), d) for d in rng.normal(size=(12, m.dim))]
    stacked = np.array(points)
    cols = np.column_stack([m.to_data(x) for x in points])
    assert np.array_equal(m.to_data_many(stacked), cols)
    if name != "SO3":  # its wire forms are matrices_to_quats' (above), not matrix_to_quat's
        assert m.codec.encode_many(points) == [m.codec.encode(x) for x in points]
        assert m.codec.encode_columns(cols) == Codec.encode_columns(m.codec, cols)


def test_flat_attitudes_are_the_per_step_construction() -> None:
    rng = np.random.default_rng(5)
    acc = rng.normal(size=(50, 3)) * 4.0
    window = FlatWindow("quadrotor", 9.81, 1.0, np.zeros(3))  # CasADi's VM
    for yaw in (0.0, 0.7, -2.5):
        R = window.attitudes(acc, yaw)
        for k in range(acc.shape[0]):
            one = window.attitudes(acc[k : k + 1], yaw)[0]  # a one-point window
            np.testing.assert_allclose(R[k], one, rtol=0, atol=1e-15)
            f = acc[k] + [0.0, 0.0, 9.81]
            np.testing.assert_allclose(R[k].T @ R[k], np.eye(3), atol=1e-14)  # a rotation
            np.testing.assert_allclose(R[k][:, 2], f / np.linalg.norm(f), atol=1e-14)  # thrust
            assert abs(R[k][:, 1] @ [np.cos(yaw), np.sin(yaw), 0.0]) < 1e-12  # heading yaw


def test_a_solve_window_in_the_kernels_is_the_virtual_machines() -> None:
    problem = load_problem("problems/figure_eight.yaml")
    solver = Solver(problem)
    assert solver.program.flat is not None  # a flat preset on a path: its kernels built
    vm = ReferenceTrajectory(problem)
    N, dt = problem.horizon.steps, problem.horizon.dt
    for t0 in (0.0, 1.3, 7.9):
        a, b = solver.reference.window_arrays(t0, dt, N + 1), vm.window_arrays(t0, dt, N + 1)
        np.testing.assert_allclose(a["R"], b["R"], rtol=0, atol=1e-15)
        np.testing.assert_allclose(
            solver.reference.controls_array(a, N + 1, dt),
            vm.controls_array(b, N + 1, dt),
            rtol=0,
            atol=1e-12,
        )


def test_the_feed_forward_rate_across_a_half_turn_is_the_numeric_log() -> None:
    window = FlatWindow("quadrotor", 9.81, 1.0, np.zeros(3))
    R = window.attitudes(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -19.62]]), 0.0)  # thrust flips
    U = window.feedforward(R, np.zeros((2, 3)), 0.1)
    # the closed form loses the axis at pi (sin ~ 0): the near-pi step is Log'd numerically
    np.testing.assert_allclose(np.abs(U[0, :3]), [np.pi / 0.1, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(U[0, 3], 9.81)


def test_attitude_keyframes_are_held_and_slerped_at_constant_rate() -> None:
    problem = load_problem("problems/attitude.yaml")
    ref = ReferenceTrajectory(problem)
    kf = problem.reference.keyframes
    Ra, Rb = quat_to_matrix(kf[0].q), quat_to_matrix(kf[-1].q)
    w = log_so3(Ra.T @ Rb) / (kf[-1].t - kf[0].t)
    window = ref.window_arrays(-1.0, 1.0, 11)  # t = -1 .. 9
    for k, t in enumerate(np.arange(-1.0, 10.0)):
        if t <= kf[0].t:
            want, rate = Ra, np.zeros(3)
        elif t > kf[-1].t:
            want, rate = Rb, np.zeros(3)
        else:
            want, rate = Ra @ exp_so3(w * (t - kf[0].t)), w
        np.testing.assert_allclose(window["R"][k], want, atol=1e-14)
        np.testing.assert_allclose(window["omega"][k], rate, atol=1e-15)


@pytest.mark.parametrize("name", PROBLEMS)
def test_every_reference_window_has_a_point_per_step_and_a_control_per_interval(name) -> None:
    problem = load_problem(f"problems/{name}.yaml")
    ref = ReferenceTrajectory(problem)
    N, dt = problem.horizon.steps, problem.horizon.dt
    arrays = ref.window_arrays(1.3, dt, N + 1)
    assert set(arrays) == problem._reference_targets()
    for c, x in arrays.items():
        m = manifold(problem.state[c])
        assert m.to_data_many(x).shape == (m.data, N + 1) and np.isfinite(x).all()
    U = ref.controls_array(arrays, N + 1, dt)
    assert U.shape == (N, problem.control_dim) and np.isfinite(U).all()


def test_a_stopped_path_keeps_the_heading_it_last_moved_along() -> None:
    """car.yaml: east to (12, 0) by t = 4, north to (12, 12) by t = 8, then parked."""
    problem = load_problem("problems/car.yaml")
    ref = ReferenceTrajectory(problem)
    heading = ref.context(0.0, 1.0, 12)["context.yaw"]  # t = 0 .. 11
    assert heading[:4].tolist() == [0.0] * 4
    assert heading[5:].tolist() == [math.atan2(12.0, 0.0)] * 7
    pose = ref.window_arrays(20.0, 0.1, 3)["pose"]
    assert pose.tolist() == [[12.0, 12.0, math.pi / 2]] * 3


def _with_rate_sigma(sigma) -> Problem:
    data = load_problem("problems/circle.yaml").model_dump(mode="json", exclude_unset=True)
    for f in data["factors"]:
        if f["type"] == "control_rate":
            f["sigma"] = sigma
    return Problem.model_validate(data)


@pytest.mark.parametrize("sigma", [0.3, [0.4, 0.4, 0.4, 0.4], [0.5, 0.5, 0.5, 1.0]])
def test_reported_control_rate_residuals_are_gtsams_factor_errors(sigma) -> None:
    """Isotropic (one sigma, or all equal: gtsam makes those isotropic) and diagonal noise."""
    solver = Solver(_with_rate_sigma(sigma))
    state = {c: list(v) for c, v in solver.problem.initial_state.items()}
    sol = solver.solve(state, 0.0)
    point = solver._optimizer.holds  # the chain solver's iterate: gtsam Values of it
    values = solver.compiled.values_from(point.columns, point.controls)
    graph = solver.compiled.graph
    for f in solver.compiled.catalogue:
        if f.family is None:
            want = math.sqrt(2.0 * graph.at(f.index).error(values))
            assert sol.residuals[f.name] == pytest.approx(want, rel=1e-14, abs=1e-300)


@pytest.mark.parametrize("name", ["multi_obstacle", "rover", "car"])
def test_hinge_check_agrees_with_the_per_family_loop(name: str) -> None:
    solver = Solver(load_problem(f"problems/{name}.yaml"))
    state = {c: list(v) for c, v in solver.problem.initial_state.items()}
    solver.solve(state, 0.0)
    plan = solver._hinges
    rng = np.random.default_rng(4)
    for scale in (1e-4, 1e-2, 1.0):
        residual = rng.normal(size=solver.program.residual.shape) * scale
        residual[:, ::3] = np.round(residual[:, ::3], 2)  # ties: the loop's order breaks them
        for tolerance in (1e9, 1e-3, 1e-5, 0.0):
            assert plan.worst(residual, tolerance) == plan._loop(residual, tolerance, 5)
    residual[plan.entries[0][0].start, int(plan.entries[0][1][0])] = np.nan
    top, _ = plan.worst(residual, 1e9)  # a NaN row: the loop's answer (inf), never NaN
    assert top == math.inf
