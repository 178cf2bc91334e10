"""Compiled factor kernels: native and CasADi-VM backends agree with CasADi, in place."""

from __future__ import annotations

import logging
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from service.compiler import kernels
from service.compiler.kernels import build, find_compiler

BACKENDS = ["native", "casadi"]
needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")


def small() -> ca.Function:
    x = ca.SX.sym("x", 3)
    A = ca.SX.sym("A", 3, 3)
    y = ca.sin(x) * x[0] + ca.mtimes(A, x)
    return ca.Function(
        "small", [x, A], [y, ca.jacobian(y, x), ca.mtimes(A.T, A), ca.sum1(y)], ["x", "A"], []
    )


def mapped(n: int = 20) -> ca.Function:
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    r = ca.vertcat(ca.cos(x[0]) * u[0], x[1:] * u[1], ca.exp(-x[2] * x[3]))
    step = ca.Function("step", [x, u], [r, ca.jacobian(r, x), ca.jacobian(r, u)])
    X, U = ca.MX.sym("X", 4, n), ca.MX.sym("U", 2, n)
    return ca.Function("horizon", [X, U], step.map(n)(X, U))


def sparse() -> ca.Function:
    x = ca.SX.sym("x", 3)
    D = ca.SX.sym("D", ca.Sparsity.diag(3))
    return ca.Function("sparse", [x, D], [ca.diag(ca.sin(x)), ca.mtimes(D, x), D * 2])


def check(lib: kernels.KernelLibrary, fn: ca.Function, rng: np.random.Generator) -> None:
    k = lib[fn.name()]
    inputs_before = [id(a) for a in k.inputs]
    outputs_before = [id(a) for a in k.outputs]
    for _ in range(3):  # changing inputs in place and calling again
        for a in k.inputs:
            a[...] = rng.standard_normal(a.shape)
        k()
        want = fn.call([ca.DM(a) for a in k.inputs])
        assert len(k.outputs) == len(want)
        for out, ref in zip(k.outputs, want, strict=True):
            assert out.shape == ref.shape and out.dtype == np.float64
            np.testing.assert_allclose(out, ref.full(), rtol=0, atol=1e-12)
    assert [id(a) for a in k.inputs] == inputs_before
    assert [id(a) for a in k.outputs] == outputs_before
    assert all(a.flags.f_contiguous for a in k.inputs + k.outputs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_casadi(backend: str, tmp_path: Path) -> None:
    if backend == "native" and find_compiler() is None:
        pytest.skip("no C compiler")
    fns = [small(), mapped()]
    lib = build(fns, backend=backend, cache_dir=tmp_path)
    assert lib.backend == backend
    assert set(lib.kernels) == {"small", "horizon"}
    assert lib["horizon"].inputs[0].shape == (4, 20)
    assert [o.shape for o in lib["small"].outputs] == [(3, 1), (3, 3), (3, 3), (1, 1)]
    rng = np.random.default_rng(0)
    for fn in fns:
        check(lib, fn, rng)


@pytest.mark.parametrize("backend", BACKENDS)
def test_sparse_is_densified(backend: str, tmp_path: Path) -> None:
    if backend == "native" and find_compiler() is None:
        pytest.skip("no C compiler")
    fn = sparse()
    lib = build([fn], backend=backend, cache_dir=tmp_path)
    k = lib["sparse"]
    assert [a.shape for a in k.inputs] == [(3, 1), (3, 3)]
    x = np.array([0.1, 0.2, 0.3])
    k.inputs[0][:, 0] = x
    k.inputs[1][...] = np.arange(9.0).reshape(3, 3)  # off-diagonal entries must be ignored
    k()
    d = np.array([0.0, 4.0, 8.0])
    np.testing.assert_allclose(k.outputs[0], np.diag(np.sin(x)), atol=1e-15)
    np.testing.assert_allclose(k.outputs[1][:, 0], d * x, atol=1e-15)
    np.testing.assert_allclose(k.outputs[2], np.diag(2 * d), atol=1e-15)
    check(lib, fn, np.random.default_rng(1))


@needs_cc
def test_cache(tmp_path: Path) -> None:
    first = build([small()], backend="native", cache_dir=tmp_path)
    assert not first.cache_hit and first.compile_seconds > 0
    assert first.path is not None and first.path.parent == tmp_path and first.path.suffix == ".so"
    assert first.size_bytes == first.path.stat().st_size > 0
    again = build([small()], backend="native", cache_dir=tmp_path)
    assert again.cache_hit and again.compile_seconds == 0.0 and again.path == first.path
    check(again, small(), np.random.default_rng(2))
    other = build([mapped()], backend="native", cache_dir=tmp_path)
    assert not other.cache_hit and other.path != first.path
    libs = [first.path.name, other.path.name]
    # each with its digest and its build lock beside it
    want = sorted(libs + [f"{name}.{x}" for name in libs for x in ("sha256", "lock")])
    assert sorted(p.name for p in tmp_path.iterdir()) == want


def test_cache_dir_resolution(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("GRAPHMPC_CACHE_DIR", str(tmp_path / "a"))
    assert kernels.default_cache_dir() == tmp_path / "a"
    monkeypatch.delenv("GRAPHMPC_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert kernels.default_cache_dir() == tmp_path / "xdg" / "graphmpc" / "kernels"


def test_fallback_warns_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    monkeypatch.setattr(kernels, "_warned", False)
    caplog.set_level(logging.WARNING, logger="graphmpc")
    fn = small()
    lib = build([fn], compiler="/nonexistent/cc", cache_dir=tmp_path)
    assert lib.backend == "casadi" and lib.path is None and lib.size_bytes == 0
    warnings = [r for r in caplog.records if r.name == "graphmpc"]
    assert len(warnings) == 1 and "no C compiler" in warnings[0].getMessage()
    check(lib, fn, np.random.default_rng(3))
    build([fn], compiler="/nonexistent/cc", cache_dir=tmp_path)
    assert len([r for r in caplog.records if r.name == "graphmpc"]) == 1
    with pytest.raises(RuntimeError, match="no C compiler"):
        build([fn], backend="native", compiler="/nonexistent/cc", cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


@needs_cc
def test_compile_failure(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(kernels, "_warned", False)
    # `false` is a "compiler" that always fails: native raises with context, auto falls back.
    with pytest.raises(RuntimeError, match="compiling factor kernels failed"):
        build([small()], backend="native", compiler="false", cache_dir=tmp_path)
    assert build([small()], compiler="false", cache_dir=tmp_path).backend == "casadi"
    assert [p.suffix for p in tmp_path.iterdir()] == [".lock"]  # no library, no temp file


def test_duplicate_names_rejected() -> None:
    with pytest.raises(ValueError, match="unique"):
        build([small(), small()], backend="casadi")


@needs_cc
def test_every_optimisation_level_computes_the_same_numbers(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """GRAPHMPC_KERNEL_OPT trades compile time for kernel speed, never results: a rover's stage
    kernel (RK4 on SE(2), its Jacobians) gives the same outputs at -O0, -O1 and -O3 (none
    enables fast-math; bit for bit where the target has no fused multiply-add to contract to)."""
    import platform

    from schemas.problem import Problem
    from service.compiler.program import Program
    from tests.conftest import rover_dict

    problem = Problem.model_validate(
        rover_dict(
            reference={"type": "setpoint", "state": {"pose": [2.0, 1.0, 0.0]}},
            factors=[
                {"type": "dynamics"},
                {"type": "reference", "sigma": {"pose": [0.1, 0.1, 0.5]}},
            ],
        )
    )
    outputs, paths = {}, set()
    for level in ("-O0", "-O1", "-O3"):
        monkeypatch.setenv("GRAPHMPC_KERNEL_OPT", level)
        monkeypatch.setenv("GRAPHMPC_CACHE_DIR", str(tmp_path))
        program = Program(problem, backend="native")
        paths.add(program.library.path)
        k = program.kernel
        for i, a in enumerate(k.inputs):
            a[...] = np.random.default_rng(i).standard_normal(a.shape)
        k()
        outputs[level] = [o.copy() for o in k.outputs]
    assert len(paths) == 3  # the level is part of the cache key
    exact = platform.machine() in ("x86_64", "AMD64")
    for level in ("-O0", "-O1"):
        for got, want in zip(outputs[level], outputs["-O3"], strict=True):
            if exact:
                assert np.array_equal(got, want, equal_nan=True), level
            else:
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_an_unknown_optimisation_level_is_refused_by_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GRAPHMPC_KERNEL_OPT", "-O3 -ffast-math")
    with pytest.raises(ValueError, match="GRAPHMPC_KERNEL_OPT must be one of"):
        kernels.optimisation_flags()
    monkeypatch.setenv("GRAPHMPC_KERNEL_OPT", "-O1")
    assert kernels.optimisation_flags()[0] == "-O1"


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_bound_buffer_is_shared_between_kernels(backend: str, tmp_path: Path) -> None:
    """`bind`: one kernel reads what another wrote, no copy; a buffer of the wrong shape is
    refused by name."""
    if backend == "native" and find_compiler() is None:
        pytest.skip("no C compiler")
    lib = build([small(), mapped(3)], backend=backend, cache_dir=tmp_path)
    first, second = lib["small"], lib["horizon"]
    reader = build([small()], backend=backend, cache_dir=tmp_path)["small"]
    reader.bind(inputs={0: first.outputs[0]})
    first.inputs[0][...] = [[0.1], [0.2], [0.3]]
    first.inputs[1][...] = np.eye(3)
    first()
    reader.inputs[1][...] = np.eye(3)
    reader()
    x = first.outputs[0].ravel()
    want = np.sin(x) * x[0] + x  # small(x, I) at x = small(x0, I)
    np.testing.assert_allclose(reader.outputs[0].ravel(), want, rtol=1e-14)
    with pytest.raises(ValueError, match="cannot bind a float64 \\(4, 3\\) array"):
        reader.bind(inputs={0: second.inputs[0]})


@needs_cc
def test_a_fast_start_runs_at_o0_then_the_same_kernels_at_o3(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Without GRAPHMPC_KERNEL_OPT a fast start builds at -O0 and upgrades every kernel in
    place once -O3 is built (same buffers, same numbers); the next build finds -O3 cached and
    starts there. A level set explicitly is never a fast start."""
    monkeypatch.delenv("GRAPHMPC_KERNEL_OPT", raising=False)
    lib = build([small(), mapped(5)], cache_dir=tmp_path, fast_start=True)
    assert lib.level == "-O0" and lib.path is not None
    fast_path = lib.path
    k = lib["horizon"]
    buffers = [id(a) for a in (*k.inputs, *k.outputs)]
    for i, a in enumerate(k.inputs):
        a[...] = np.random.default_rng(i).standard_normal(a.shape)
    k()
    before = [o.copy() for o in k.outputs]
    assert lib.wait(timeout=120.0)
    assert lib.level == "-O3" and lib.path != fast_path and lib.optimise_seconds > 0.0
    assert [id(a) for a in (*k.inputs, *k.outputs)] == buffers
    for o in k.outputs:
        o[...] = np.nan
    k()
    for got, want in zip(k.outputs, before, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
    again = build([small(), mapped(5)], cache_dir=tmp_path, fast_start=True)
    assert again.level == "-O3" and again.cache_hit and again.wait(timeout=0.0)
    monkeypatch.setenv("GRAPHMPC_KERNEL_OPT", "-O1")
    fixed = build([small()], cache_dir=tmp_path, fast_start=True)
    assert fixed.level == "-O1" and fixed.wait(timeout=0.0)


def test_compile_jobs_come_from_the_environment_or_the_cores(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("GRAPHMPC_KERNEL_JOBS", "3")
    assert kernels.compile_jobs() == 3
    for bad in ("0", "-1", "two", "1.5"):
        monkeypatch.setenv("GRAPHMPC_KERNEL_JOBS", bad)
        with pytest.raises(ValueError, match="GRAPHMPC_KERNEL_JOBS must be a positive integer"):
            kernels.compile_jobs()
    monkeypatch.delenv("GRAPHMPC_KERNEL_JOBS")
    assert 1 <= kernels.compile_jobs() <= 4
