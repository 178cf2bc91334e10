"""The kernel cache trusts nothing it did not verify (issue 23, D2-D5): a library is loaded only
from a directory only this user can write, with its size and sha256 digest beside it and every
expected symbol in it; anything else is rebuilt with one log line. The key is the generated C,
the cache is bounded, and a library no kernel uses is unloaded."""

from __future__ import annotations

import gc
import logging
import os
import shutil
import stat
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from service.compiler import kernels
from service.compiler.kernels import build, find_compiler

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
PROBLEMS = Path(__file__).parents[2] / "problems"


def fn(name: str = "small", k: float = 1.0) -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.sin(x) * k, ca.jacobian(ca.sin(x) * k, x)])


def works(lib: kernels.KernelLibrary, name: str = "small", k: float = 1.0) -> bool:
    kern = lib[name]
    kern.inputs[0][:, 0] = [0.1, 0.2, 0.3]
    kern()
    return np.allclose(kern.outputs[0][:, 0], k * np.sin([0.1, 0.2, 0.3]), atol=1e-14)


def replace(path: Path, data: bytes) -> None:
    """Give `path` new content as a new file: the old one may still be mapped in this process
    (writing it in place would change the code under a loaded library)."""
    path.unlink()
    path.write_bytes(data)


def stale_lines(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if "stale" in r.getMessage()]


def test_a_library_is_written_with_its_size_and_digest_beside_it(tmp_path: Path) -> None:
    lib = build([fn()], backend="native", cache_dir=tmp_path / "new")
    assert lib.path is not None and not lib.cache_hit
    tag, key, digest, size = lib.path.with_name(lib.path.name + ".sha256").read_text().split()
    assert tag == "graphmpc-kernel" and key == lib.path.stem
    assert int(size) == lib.path.stat().st_size
    import hashlib

    assert digest == hashlib.sha256(lib.path.read_bytes()).hexdigest()
    assert stat.S_IMODE((tmp_path / "new").stat().st_mode) == 0o700  # created private
    assert not stat.S_IMODE(lib.path.stat().st_mode) & 0o022
    assert build([fn()], backend="native", cache_dir=tmp_path / "new").cache_hit


def test_a_corrupted_library_of_the_right_size_is_rebuilt_not_loaded(tmp_path, caplog) -> None:
    first = build([fn()], backend="native", cache_dir=tmp_path)
    data = bytearray(first.path.read_bytes())
    data[len(data) // 2 :] = bytes(len(data) - len(data) // 2)  # zeros: same size, other bytes
    replace(first.path, bytes(data))
    with caplog.at_level(logging.WARNING, "graphmpc"):
        again = build([fn()], backend="native", cache_dir=tmp_path)
    assert not again.cache_hit and works(again)
    assert len(stale_lines(caplog)) == 1 and "digest" in stale_lines(caplog)[0]
    assert build([fn()], backend="native", cache_dir=tmp_path).cache_hit  # the rebuilt one


def test_a_library_without_its_digest_is_rebuilt(tmp_path, caplog) -> None:
    first = build([fn()], backend="native", cache_dir=tmp_path)
    first.path.with_name(first.path.name + ".sha256").unlink()
    with caplog.at_level(logging.WARNING, "graphmpc"):
        again = build([fn()], backend="native", cache_dir=tmp_path)
    assert not again.cache_hit and works(again) and len(stale_lines(caplog)) == 1


def test_another_problems_kernel_under_the_expected_name_is_rebuilt(tmp_path, caplog) -> None:
    """D3: a valid library of other functions under our name. Its own digest file names its
    own key; rewritten to name ours, the key compiled into the library still tells it apart
    (every kernel exports the same symbol names): stale, never an AttributeError or a load."""
    ours = build([fn(k=2.0)], backend="native", cache_dir=tmp_path)
    other = build([fn(k=3.0)], backend="native", cache_dir=tmp_path / "o")
    path, side = ours.path, Path(f"{ours.path}.sha256")
    del ours
    gc.collect()
    other_side = other.path.with_name(other.path.name + ".sha256")
    for forged in (False, True):
        replace(path, other.path.read_bytes())
        if other_side.exists():
            text = other_side.read_text()
            side.write_text(text.replace(other.path.stem, path.stem) if forged else text)
        caplog.clear()
        with caplog.at_level(logging.WARNING, "graphmpc"):
            again = build([fn(k=2.0)], backend="native", cache_dir=tmp_path)
        assert again.backend == "native" and not again.cache_hit and works(again, k=2.0)
        why = "built from other code" if forged else "that of another kernel"
        assert len(stale_lines(caplog)) == 1 and why in stale_lines(caplog)[0]
        del again
        gc.collect()


def _plant(path: Path, marker: Path, tmp_path: Path) -> None:
    """A library whose constructor writes `marker` when it is loaded, at `path`."""
    src = tmp_path / "evil.c"
    src.write_text(
        "#include <stdio.h>\n"
        "__attribute__((constructor)) static void run(void) {\n"
        f'  FILE *f = fopen("{marker}", "w"); if (f) {{ fputs("ran", f); fclose(f); }}\n'
        "}\n"
    )
    cc = find_compiler()
    assert cc is not None
    path.unlink()
    subprocess.run([*cc, "-shared", "-fPIC", "-o", str(path), str(src)], check=True)


def test_a_planted_library_without_a_valid_digest_never_runs(tmp_path, caplog) -> None:
    """D4: code planted under a kernel's (predictable) name is never dlopened."""
    cache = tmp_path / "cache"
    path = build([fn()], backend="native", cache_dir=cache).path
    gc.collect()
    marker = tmp_path / "ran"
    _plant(path, marker, tmp_path)
    with caplog.at_level(logging.WARNING, "graphmpc"):
        again = build([fn()], backend="native", cache_dir=cache)
    assert not marker.exists(), "the planted constructor ran inside the service"
    assert works(again) and len(stale_lines(caplog)) == 1


def test_a_cache_directory_others_can_write_is_refused(tmp_path, caplog, monkeypatch) -> None:
    """D4: a world-writable directory may hold anyone's code: nothing in it is loaded, and the
    kernel is built in a private directory instead, with one warning naming the reason."""
    shared = tmp_path / "shared"
    shared.mkdir()
    path = build([fn()], backend="native", cache_dir=shared).path
    gc.collect()
    marker = tmp_path / "ran"
    _plant(path, marker, tmp_path)  # its digest file is still the good one's: no matter
    os.chmod(shared, 0o777)
    monkeypatch.setattr(kernels, "_private", None, raising=False)  # no private dir made yet
    with caplog.at_level(logging.WARNING, "graphmpc"):
        lib = build([fn()], backend="native", cache_dir=shared)
    assert not marker.exists() and works(lib)
    assert lib.path is not None and lib.path.parent != shared
    assert stat.S_IMODE(lib.path.parent.stat().st_mode) == 0o700
    refused = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(refused) == 1 and "writable by group or others" in refused[0]
    shutil.rmtree(lib.path.parent, ignore_errors=True)


def test_a_library_others_can_write_is_rebuilt(tmp_path, caplog) -> None:
    first = build([fn()], backend="native", cache_dir=tmp_path)
    os.chmod(first.path, 0o666)
    with caplog.at_level(logging.WARNING, "graphmpc"):
        again = build([fn()], backend="native", cache_dir=tmp_path)
    assert not again.cache_hit and works(again)
    assert "writable by group or others" in stale_lines(caplog)[0]
    assert not stat.S_IMODE(again.path.stat().st_mode) & 0o022


def test_the_cache_is_bounded_least_recently_used_first(tmp_path, monkeypatch) -> None:
    first = build([fn(k=1.5)], backend="native", cache_dir=tmp_path)
    one = first.path.stat().st_size  # all three the same size (k is a constant in the C)
    monkeypatch.setenv("GRAPHMPC_CACHE_MAX_MB", str(2.5 * one / (1 << 20)))  # room for two
    os.utime(first.path, (1, 1))  # used long ago
    second = build([fn(k=2.0)], backend="native", cache_dir=tmp_path)
    os.utime(second.path, (2, 2))
    third = build([fn(k=3.0)], backend="native", cache_dir=tmp_path)
    left = sorted(p.name for p in tmp_path.glob("*.so"))
    assert left == sorted([second.path.name, third.path.name])
    assert not Path(f"{first.path}.sha256").exists()
    assert works(first, k=1.5)  # what is loaded stays usable after its file is removed


def _mapped(path: Path) -> bool:
    return str(path) in Path("/proc/self/maps").read_text()


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
def test_a_library_no_kernel_uses_is_unloaded(tmp_path) -> None:
    """D5: a swapped-out problem's kernel does not stay mapped for the life of the process."""
    lib = build([fn(k=4.0)], backend="native", cache_dir=tmp_path)
    path = lib.path
    kern = lib["small"]
    del lib
    gc.collect()
    assert _mapped(path)  # a kernel of it still lives
    del kern
    gc.collect()
    assert not _mapped(path)


def test_editing_what_compiles_to_nothing_builds_nothing(tmp_path, monkeypatch) -> None:
    """D5: description and solver.iterations are not in the generated C, so not in the key."""
    from schemas.load import load_problem
    from service.compiler.program import Program

    monkeypatch.setenv("GRAPHMPC_CACHE_DIR", str(tmp_path))
    problem = load_problem(PROBLEMS / "rover.yaml")  # a small kernel: this cache starts empty
    first = Program(problem, backend="native").library
    solver = problem.solver.model_copy(update={"iterations": problem.solver.iterations + 3})
    edited = problem.model_copy(update={"description": "another text", "solver": solver})
    again = Program(edited, backend="native").library
    assert again.cache_hit and again.path == first.path
    assert len(list(tmp_path.glob("*.so"))) == 1


def test_a_change_of_sigmas_builds_nothing_and_weighs_as_the_new_sigmas_say(
    tmp_path, monkeypatch
) -> None:
    """Issue 21: the whitening and the control bounds are the kernel's runtime data, not
    constants in its C. Rovers whose reference sigmas or bounds differ share one library; at
    the same point each one's reference rows are the raw rows over its own sigmas (every other
    row the same), its bound rows the violations of its own bounds."""
    import yaml

    from schemas.problem import Problem
    from service.compiler.program import Program

    monkeypatch.setenv("GRAPHMPC_CACHE_DIR", str(tmp_path))
    data = yaml.safe_load((PROBLEMS / "rover.yaml").read_text())
    ref = next(f for f in data["factors"] if f["type"] == "reference")
    a = Program(Problem.model_validate(data), backend="native")
    old = np.broadcast_to(np.asarray(ref["sigma"]["pose"], float), (3,)).copy()
    new = old * np.array([2.0, 0.5, 4.0])
    ref["sigma"]["pose"] = new.tolist()
    b = Program(Problem.model_validate(data), backend="native")
    assert b.library.cache_hit and b.library.path == a.library.path
    assert len(list(tmp_path.glob("*.so"))) == 1
    rng = np.random.default_rng(4)
    for prog in (a, b):
        for col in prog.columns:
            col[...] = rng.normal(size=col.shape)
        prog.controls[...] = rng.normal(size=prog.controls.shape)
        rng = np.random.default_rng(4)  # the same point for both
        prog.evaluate()
    i = next(j for j, f in enumerate(a.families) if f.kind == "reference")
    rows = slice(a.offsets[i], a.offsets[i] + a.families[i].rows)
    np.testing.assert_allclose(b.residual[rows], a.residual[rows] * (old / new)[:, None])
    other = np.ones(a.stage_rows, dtype=bool)
    other[rows] = False
    np.testing.assert_array_equal(b.residual[other], a.residual[other])
    # so are the control bounds: other bounds, the same library, rows at the new bounds
    lo, hi = [-0.1, -0.2], [0.3, 0.4]
    for spec, low, high in zip(data["controls"].values(), lo, hi, strict=True):
        spec["min"], spec["max"] = [low] * spec.get("dim", 1), [high] * spec.get("dim", 1)
    c = Program(Problem.model_validate(data), backend="native")
    assert c.library.cache_hit and c.library.path == a.library.path
    for col, col_a in zip(c.columns, a.columns, strict=True):
        col[...] = col_a
    c.controls[...] = a.controls
    c.evaluate()
    j = next(j for j, f in enumerate(c.families) if f.kind == "control_bounds")
    fam = c.families[j]
    sigma = 1.0 / np.diag(fam.whiten)
    U = c.controls
    want = np.maximum(U - np.array(hi)[:, None], 0) + np.maximum(np.array(lo)[:, None] - U, 0)
    got = c.residual[c.offsets[j] : c.offsets[j] + fam.rows, : U.shape[1]] * sigma[:, None]
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.any(want > 0)  # the random controls do cross the new bounds
    # and the control rate's sigma: the same library, its cost term by the new weights
    rate = next(f for f in data["factors"] if f["type"] == "control_rate")
    old_w = 1.0 / np.asarray(rate["sigma"], float)
    rate["sigma"] = [0.5, 0.25]
    d = Program(Problem.model_validate(data), backend="native")
    assert d.library.cache_hit and d.library.path == a.library.path
    costs = []
    for prog in (c, d):
        for col, col_a in zip(prog.columns, a.columns, strict=True):
            col[...] = col_a
        prog.controls[...] = a.controls
        prog.evaluate()
        prog.measure_kernel()
        costs.append(float(prog.measure_kernel.outputs[0][0, 0]))
    cost_c, cost_d = costs
    dU = np.diff(a.controls, axis=1)
    new_w = np.array([2.0, 4.0])
    expect = 0.5 * np.sum(dU**2 * (new_w**2 - old_w**2)[:, None])
    assert cost_d - cost_c == pytest.approx(expect, rel=1e-9)


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
def test_a_swapped_out_problems_kernel_is_unloaded(tmp_path, monkeypatch) -> None:
    from schemas.load import parse_problem
    from service.server.instance import Instance

    monkeypatch.setenv("GRAPHMPC_CACHE_DIR", str(tmp_path))
    text = (PROBLEMS / "rover.yaml").read_text()  # a small kernel: this cache starts empty
    inst = Instance("rover", parse_problem(text), text)
    old = inst.solver.program.library.path
    assert "steps: 20" in text
    inst.swap(text.replace("steps: 20", "steps: 12"))
    gc.collect()
    assert inst.solver.program.library.path != old
    assert _mapped(inst.solver.program.library.path) and not _mapped(old)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown needs root")
def test_a_library_or_directory_of_another_user_is_not_trusted(tmp_path, caplog, monkeypatch):
    first = build([fn(k=5.0)], backend="native", cache_dir=tmp_path / "c")
    os.chown(first.path, 65534, -1)
    with caplog.at_level(logging.WARNING, "graphmpc"):
        again = build([fn(k=5.0)], backend="native", cache_dir=tmp_path / "c")
    assert not again.cache_hit and works(again, k=5.0) and again.path.stat().st_uid == 0
    assert "owned by uid 65534" in stale_lines(caplog)[0]
    os.chown(tmp_path / "c", 65534, -1)
    monkeypatch.setattr(kernels, "_private", None, raising=False)
    with caplog.at_level(logging.WARNING, "graphmpc"):
        lib = build([fn(k=5.0)], backend="native", cache_dir=tmp_path / "c")
    assert lib.path.parent != tmp_path / "c" and works(lib, k=5.0)
    assert any("directory owned by uid 65534" in r.getMessage() for r in caplog.records)
    shutil.rmtree(lib.path.parent, ignore_errors=True)
