"""CasADi Functions -> generated C -> shared library cached by content hash -> in-place calls.

`build(functions)` returns a `KernelLibrary` of `Kernel`s. Each kernel owns preallocated
column-major float64 buffers: write `kernel.inputs[i][...] = value`, call `kernel()`, read
`kernel.outputs[j]`. A call allocates nothing and costs one ctypes call (native backend) or one
CasADi FunctionBuffer evaluation (casadi backend, the fallback when no C compiler works).

One Kernel must not be called from two threads at once: it owns its work arrays and buffers.
Build one library per thread instead (a cache hit costs a dlopen and a few allocations).

Function names are exported C symbols; the .so stays loaded for the life of the process.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import secrets
import shlex
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

log = logging.getLogger("graphmpc")

# -O3 over -O2: ~10-15% faster kernels, same compile time (~0.2 s), bitwise-equal results
# (neither enables fast-math). No -march=native: a cache dir may be shared across hosts.
_FLAGS = ("-O3", "-fPIC", "-shared")
_SOURCE = "graphmpc_kernels"  # fixed file name, so the C (whose symbol prefix it sets) is hashable
# casadi_int pinned explicitly so _CINT is right by construction (also checked at load).
_CODEGEN = {"with_header": False, "casadi_int": "long long int", "casadi_real": "double"}
_CINT = ctypes.c_longlong
_DPTR = ctypes.POINTER(ctypes.c_double)
_warned = False  # the fallback warning is logged once per process


class Kernel:
    """One function's buffers: `inputs`/`outputs` have shape fn.size_in(i)/size_out(j), order F.

    Never rebind `inputs[i]` (the compiled call holds its address); assign into it instead.
    """

    def __init__(self, fn: ca.Function):
        self.name: str = fn.name()
        self.inputs: list[np.ndarray] = [
            np.zeros(fn.size_in(i), order="F") for i in range(fn.n_in())
        ]
        self.outputs: list[np.ndarray] = [
            np.zeros(fn.size_out(i), order="F") for i in range(fn.n_out())
        ]

    def __call__(self) -> None:
        raise NotImplementedError


class _NativeKernel(Kernel):
    def __init__(self, fn: ca.Function, lib: ctypes.CDLL):
        super().__init__(fn)
        sizes = [_CINT() for _ in range(4)]
        if getattr(lib, f"{self.name}_work")(*map(ctypes.byref, sizes)):
            raise RuntimeError(f"{self.name}_work failed")
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        # arg/res may be longer than n_in/n_out: the callee uses the tail as scratch pointers.
        arg = (_DPTR * max(n_arg, len(self.inputs), 1))(
            *(a.ctypes.data_as(_DPTR) for a in self.inputs)
        )
        res = (_DPTR * max(n_res, len(self.outputs), 1))(
            *(a.ctypes.data_as(_DPTR) for a in self.outputs)
        )
        iw = (_CINT * max(n_iw, 1))()
        w = (ctypes.c_double * max(n_w, 1))()
        if (incref := getattr(lib, f"{self.name}_incref", None)) is not None:
            incref()
        checkout = getattr(lib, f"{self.name}_checkout", None)
        mem = checkout() if checkout is not None else 0  # 0 unless fn has per-call memory
        # No argtypes: passing ctypes arrays (as pointers) and a Python int (as C int, the type
        # of `mem`) through a partial was the fastest variant measured: ~0.4 us vs ~1.2 us with
        # argtypes set, ~0.8 us via a CFUNCTYPE prototype.
        self._eval = functools.partial(getattr(lib, self.name), arg, res, iw, w, mem)
        self._lib = lib

    def __call__(self) -> None:
        if self._eval():
            raise RuntimeError(f"kernel {self.name!r} returned an error")


class _CasadiKernel(Kernel):
    def __init__(self, fn: ca.Function):
        super().__init__(fn)
        self._fn = fn
        # FunctionBuffer evaluates in place on our buffers (no DM round trip, ~15x faster than
        # fn.call + copy). It wants C-contiguous memory: a 1-D view of each F-ordered buffer.
        self._buf, self._eval = fn.buffer()
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a.reshape(-1, order="F")))
        for i, a in enumerate(self.outputs):
            self._buf.set_res(i, memoryview(a.reshape(-1, order="F")))

    def __call__(self) -> None:
        self._eval()
        if self._buf.ret():
            raise RuntimeError(f"kernel {self.name!r} returned an error")


@dataclass
class KernelLibrary:
    backend: str  # "native" or "casadi"
    kernels: dict[str, Kernel]
    path: Path | None = None
    cache_hit: bool = False
    compile_seconds: float = 0.0
    size_bytes: int = 0

    def __getitem__(self, name: str) -> Kernel:
        return self.kernels[name]


def default_cache_dir() -> Path:
    """GRAPHMPC_CACHE_DIR, else $XDG_CACHE_HOME/graphmpc/kernels, else ~/.cache/graphmpc/kernels."""
    if env := os.environ.get("GRAPHMPC_CACHE_DIR"):
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "graphmpc" / "kernels"


def find_compiler(compiler: str | None = None) -> list[str] | None:
    """argv of the C compiler: `compiler`, else $CC, else cc/gcc/clang on PATH; None if absent.

    An explicit `compiler` or $CC that does not resolve gives None (no silent substitute).
    """
    spec = compiler or os.environ.get("CC")
    for cand in [spec] if spec else ["cc", "gcc", "clang"]:
        argv = shlex.split(cand)  # $CC may carry a wrapper or flags, e.g. "ccache gcc"
        if argv and (exe := shutil.which(argv[0])):
            return [exe, *argv[1:]]
    return None


def _dense(fn: ca.Function) -> ca.Function:
    """fn itself if all its inputs and outputs are dense, else an MX wrapper that makes them so."""
    sparsities = [fn.sparsity_in(i) for i in range(fn.n_in())]
    sparsities += [fn.sparsity_out(i) for i in range(fn.n_out())]
    if all(sp.is_dense() for sp in sparsities):
        return fn
    # Dense symbols: entries outside a sparse input's pattern are ignored (projected away).
    args = [ca.MX.sym(fn.name_in(i), *fn.size_in(i)) for i in range(fn.n_in())]
    outs = [ca.densify(y) for y in fn.call(args)]
    return ca.Function(fn.name(), args, outs, fn.name_in(), fn.name_out())


def _warn_once(message: str) -> None:
    global _warned
    if not _warned:
        _warned = True
        log.warning(message)


def _compile(cc: list[str], src: Path, out: Path) -> float:
    """Compile src to out atomically (concurrent builders each write a private temp file)."""
    tmp = out.with_name(f"{out.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    cmd = [*cc, *_FLAGS, "-o", str(tmp), str(src), "-lm"]
    try:
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as e:
            raise RuntimeError(f"could not run C compiler {cc[0]}: {e}") from e
        seconds = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip()[-2000:]
            msg = f"compiling factor kernels failed (exit {proc.returncode}): {shlex.join(cmd)}"
            raise RuntimeError(f"{msg}\n{tail}")
        os.replace(tmp, out)
        return seconds
    finally:
        tmp.unlink(missing_ok=True)


def _native(fns: list[ca.Function], cc: list[str], cache_dir: Path) -> KernelLibrary:
    gen = ca.CodeGenerator(f"{_SOURCE}.c", _CODEGEN)
    for fn in fns:
        gen.add(fn)
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="graphmpc-kernels-") as tmp:
        gen.generate(f"{tmp}{os.sep}")
        src = Path(tmp) / f"{_SOURCE}.c"
        h = hashlib.sha256(src.read_bytes())
        h.update("\0".join(["", *cc, *_FLAGS, "-lm"]).encode())
        path = cache_dir / f"{h.hexdigest()}.so"
        cache_hit = path.exists()
        seconds = 0.0 if cache_hit else _compile(cc, src, path)
    lib = ctypes.CDLL(str(path))
    if getattr(lib, f"{_SOURCE}_casadi_int_size")() != ctypes.sizeof(_CINT):
        raise RuntimeError(f"{path}: casadi_int is not {ctypes.sizeof(_CINT)} bytes")
    kernels: dict[str, Kernel] = {fn.name(): _NativeKernel(fn, lib) for fn in fns}
    return KernelLibrary("native", kernels, path, cache_hit, seconds, path.stat().st_size)


def build(
    functions: Sequence[ca.Function],
    *,
    backend: Literal["auto", "native", "casadi"] = "auto",
    cache_dir: Path | None = None,
    compiler: str | None = None,
) -> KernelLibrary:
    """Kernels for `functions` (unique names). "auto" is native if a C compiler works, else casadi
    with one warning per process; "native" raises RuntimeError instead of falling back."""
    if backend not in ("auto", "native", "casadi"):
        raise ValueError(f"backend must be 'auto', 'native' or 'casadi', got {backend!r}")
    fns = [_dense(fn) for fn in functions]
    names = [fn.name() for fn in fns]
    if len(set(names)) != len(names):
        raise ValueError(f"function names must be unique, got {names}")
    if backend != "casadi":
        cc = find_compiler(compiler)
        try:
            if cc is None:
                what = compiler or os.environ.get("CC") or "cc, gcc or clang on PATH"
                raise RuntimeError(f"no C compiler found ({what}; set CC)")
            return _native(fns, cc, Path(cache_dir) if cache_dir else default_cache_dir())
        except (RuntimeError, OSError) as e:
            if backend == "native":
                raise
            reason = str(e).splitlines()[0]
            _warn_once(f"{reason}; factor kernels run in CasADi's virtual machine, slower")
    return KernelLibrary("casadi", {fn.name(): _CasadiKernel(fn) for fn in fns})
