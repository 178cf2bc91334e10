"""CasADi Functions -> generated C -> shared library cached by content hash -> in-place calls.

`build(functions)` returns a `KernelLibrary` of `Kernel`s. Each kernel owns preallocated
column-major float64 buffers: write `kernel.inputs[i][...] = value`, call `kernel()`, read
`kernel.outputs[j]`. A call allocates nothing and costs one ctypes call (native backend) or one
CasADi FunctionBuffer evaluation (casadi backend, the fallback when no C compiler works).

One Kernel must not be called from two threads at once: it owns its work arrays and buffers.
Build one library per thread instead (a cache hit costs a dlopen and a few allocations).

Function names are exported C symbols, looked up per library (each is its own RTLD_LOCAL
dlopen). A library is unloaded (dlclose) once its last Kernel is garbage, where ctypes offers it.

The cache (docs/security.md, "What the kernel cache trusts"): a directory only this user can
write (created 0700; another one is refused for a private temporary directory, with a warning),
holding `<key>.so` and `<key>.so.sha256` (its size and digest, written after it, each by an
atomic rename). The key hashes the generated C, the compiler and its flags, nothing else. A
library is loaded only if it is a regular file of this user that nobody else can write, whose
size and digest match and which has every expected symbol; anything else is stale: one log
line, rebuilt, never a crash. The cache is bounded: least recently used libraries are removed
beyond GRAPHMPC_CACHE_MAX_MB (default 256).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import functools
import hashlib
import logging
import os
import secrets
import shlex
import shutil
import signal
import stat
import subprocess
import tempfile
import threading
import time
import weakref
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

log = logging.getLogger("graphmpc")

# -O3 by default: circle.yaml's stage kernel runs 38 us at -O3, 53 us at -O1 and 395 us at -O0,
# and compiles in 5.0 s, 2.8 s and 1.1 s. GRAPHMPC_KERNEL_OPT picks another level (one of
# _OPT_LEVELS; the test suite uses -O1); none enables fast-math, so every level computes the same
# bits. No -march=native: a cache dir may be shared across hosts.
_OPT_DEFAULT = "-O3"
_OPT_LEVELS = ("-O0", "-O1", "-O2", "-O3", "-Os")
_FAST_LEVEL = "-O0"  # a fast start's first build (build(fast_start=True))
# A library's C is split into _UNITS translation units of about equal size, compiled at once
# (gcc uses one core, and a cold build is mostly gcc): a fixed number, so that the cache key
# (which hashes the units) is the same on every machine; GRAPHMPC_KERNEL_JOBS says how many
# compilers run at once (the test suite: 1, its workers already fill the cores)
_UNITS = 2
_JOBS_MAX = 4
_BACKGROUND_NICE = 10  # a fast start's optimised build yields the CPU to the solver it serves


def compile_jobs() -> int:
    """Compilers one build runs at once: GRAPHMPC_KERNEL_JOBS (a positive integer), else the
    CPU count, at most 4. A bad value is an error naming the variable."""
    text = os.environ.get("GRAPHMPC_KERNEL_JOBS", "").strip()
    if not text:
        return max(1, min(_JOBS_MAX, os.cpu_count() or 1))
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"GRAPHMPC_KERNEL_JOBS must be a positive integer, got {text!r}")
    return int(text)


_FLAGS = ("-fPIC", "-shared")
_SOURCE = "graphmpc_kernels"  # fixed file name, so the C (whose symbol prefix it sets) is hashable
# casadi_int pinned explicitly so _CINT is right by construction (also checked at load).
_CODEGEN = {"with_header": False, "casadi_int": "long long int", "casadi_real": "double"}
_CINT = ctypes.c_longlong
_DPTR = ctypes.POINTER(ctypes.c_double)
_warned = False  # the fallback warning is logged once per process
# RTLD_NOW: a library with an unresolved symbol fails at dlopen, not at its first call
_DLOPEN_MODE = getattr(os, "RTLD_NOW", 0) | getattr(os, "RTLD_LOCAL", 0)
_DIGEST = ".sha256"  # beside <key>.so: "graphmpc-kernel <key> <sha256 hex> <size>\n"
_DIGEST_TAG = "graphmpc-kernel"
# never follow a link, never block on a FIFO planted under a cache name
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_OPEN_FLAGS = os.O_RDONLY | _NOFOLLOW | getattr(os, "O_NONBLOCK", 0)
_KEY_SYMBOL = f"{_SOURCE}_key"  # the cache key, compiled into the library after the hashed C
_MAX_CACHE_MB = 256  # default size bound of the cache directory; GRAPHMPC_CACHE_MAX_MB
_TMP_MAX_AGE_S = 3600.0  # a builder's temp file older than this was left by a killed process
_private: Path | None = None  # this process's own cache dir once the shared one was refused
_private_lock = threading.Lock()


class Kernel:
    """One function's buffers: `inputs`/`outputs` have shape fn.size_in(i)/size_out(j), order F.

    Never rebind `inputs[i]` (the compiled call holds its address); assign into it instead, or
    `bind` it to another kernel's buffer, so one kernel reads what another wrote with no copy.
    """

    def __init__(self, fn: ca.Function | _Signature):
        self.name: str = fn.name()
        self.inputs: list[np.ndarray] = [
            np.zeros(fn.size_in(i), order="F") for i in range(fn.n_in())
        ]
        self.outputs: list[np.ndarray] = [
            np.zeros(fn.size_out(i), order="F") for i in range(fn.n_out())
        ]

    def __call__(self) -> None:
        raise NotImplementedError

    def bind(
        self,
        inputs: dict[int, np.ndarray] | None = None,
        outputs: dict[int, np.ndarray] | None = None,
    ) -> None:
        """Use these arrays as input i / output j from now on (each of the buffer's shape,
        float64, Fortran-contiguous: another kernel's buffer or a view equal to one)."""
        for which, arrays in ((self.inputs, inputs or {}), (self.outputs, outputs or {})):
            for i, a in arrays.items():
                if a.shape != which[i].shape or a.dtype != np.float64 or not a.flags.f_contiguous:
                    raise ValueError(
                        f"kernel {self.name!r}: cannot bind a {a.dtype} {a.shape} array to a "
                        f"float64 {which[i].shape} buffer (Fortran-contiguous)"
                    )
                which[i] = a
        self._rebind()

    def _rebind(self) -> None:
        raise NotImplementedError


def _symbol(lib: ctypes.CDLL, name: str):
    """lib's function `name`, None if it has none (dlsym: AttributeError). Not getattr(lib,
    name): that caches the function on the library, and the function refers back to it, a
    cycle that only the cyclic GC frees, so a library no kernel uses stayed loaded until then."""
    try:
        return lib[name]
    except AttributeError:
        return None


@dataclass(frozen=True)
class _Signature:
    """A CasADi Function's name and argument shapes: what a Kernel is made from."""

    fn_name: str
    ins: tuple[tuple[int, int], ...]
    outs: tuple[tuple[int, int], ...]

    @classmethod
    def of(cls, fn: ca.Function | _Signature) -> _Signature:
        if isinstance(fn, _Signature):
            return fn
        ins = tuple(fn.size_in(i) for i in range(fn.n_in()))
        return cls(fn.name(), ins, tuple(fn.size_out(i) for i in range(fn.n_out())))

    def name(self) -> str:
        return self.fn_name

    def n_in(self) -> int:
        return len(self.ins)

    def n_out(self) -> int:
        return len(self.outs)

    def size_in(self, i: int) -> tuple[int, int]:
        return self.ins[i]

    def size_out(self, i: int) -> tuple[int, int]:
        return self.outs[i]


class _NativeKernel(Kernel):
    def __init__(self, fn: ca.Function | _Signature, lib: ctypes.CDLL, loaded: _Loaded):
        super().__init__(fn)
        sizes = [_CINT() for _ in range(4)]
        if _symbol(lib, f"{self.name}_work")(*map(ctypes.byref, sizes)):
            raise RuntimeError(f"{self.name}_work failed")
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        # arg/res may be longer than n_in/n_out: the callee uses the tail as scratch pointers.
        arg = (_DPTR * max(n_arg, len(self.inputs), 1))()
        res = (_DPTR * max(n_res, len(self.outputs), 1))()
        self._arg, self._res = arg, res
        self._rebind()
        iw = (_CINT * max(n_iw, 1))()
        w = (ctypes.c_double * max(n_w, 1))()
        if (incref := _symbol(lib, f"{self.name}_incref")) is not None:
            incref()
        checkout = _symbol(lib, f"{self.name}_checkout")
        mem = checkout() if checkout is not None else 0  # 0 unless fn has per-call memory
        # No argtypes: passing ctypes arrays (as pointers) and a Python int (as C int, the type
        # of `mem`) through a partial was the fastest variant measured: ~0.4 us vs ~1.2 us with
        # argtypes set, ~0.8 us via a CFUNCTYPE prototype.
        self._eval = functools.partial(_symbol(lib, self.name), arg, res, iw, w, mem)
        self._lib, self._loaded = lib, loaded  # loaded while a kernel of it lives (_Loaded)
        # its shapes alone, for `KernelLibrary.fresh`: holding `fn` would keep a problem's
        # CasADi graphs alive as long as its kernels
        self._signature = _Signature.of(fn)

    def __call__(self) -> None:
        if self._eval():
            raise RuntimeError(f"kernel {self.name!r} returned an error")

    def adopt(self, other: _NativeKernel) -> None:
        """Run `other`'s code (the same function, another build of it) on this kernel's
        buffers from the next call on; this kernel keeps `other` (and so its library) alive."""
        other.bind(dict(enumerate(self.inputs)), dict(enumerate(self.outputs)))
        self._successor = other
        self._eval = other._eval  # one assignment: a call either runs the old code or the new

    def _rebind(self) -> None:
        for i, a in enumerate(self.inputs):
            self._arg[i] = a.ctypes.data_as(_DPTR)
        for i, a in enumerate(self.outputs):
            self._res[i] = a.ctypes.data_as(_DPTR)


class _CasadiKernel(Kernel):
    def __init__(self, fn: ca.Function):
        super().__init__(fn)
        self._fn = fn
        # FunctionBuffer evaluates in place on our buffers (no DM round trip, ~15x faster than
        # fn.call + copy). It wants C-contiguous memory: a 1-D view of each F-ordered buffer.
        self._buf, self._eval = fn.buffer()
        self._rebind()

    def __call__(self) -> None:
        self._eval()
        if self._buf.ret():
            raise RuntimeError(f"kernel {self.name!r} returned an error")

    def _rebind(self) -> None:
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a.reshape(-1, order="F")))
        for i, a in enumerate(self.outputs):
            self._buf.set_res(i, memoryview(a.reshape(-1, order="F")))


def interpreted(fn: ca.Function) -> Kernel:
    """A Kernel that runs `fn` in CasADi's virtual machine on its buffers: no code generation,
    no compile (a plant whose parameters a run overrides), ~15x faster than `fn(*args)`."""
    return _CasadiKernel(fn)


@dataclass
class KernelLibrary:
    backend: str  # "native" or "casadi"
    kernels: dict[str, Kernel]
    path: Path | None = None
    cache_hit: bool = False
    compile_seconds: float = 0.0
    size_bytes: int = 0
    level: str = ""  # the optimisation level its kernels run at now ("" for casadi)
    # the optimised build under way in the background (see build(fast_start=True)), if any
    _upgrade: threading.Thread | None = field(default=None, repr=False)
    optimise_seconds: float = 0.0  # the background build's compile time, once it is done

    def __getitem__(self, name: str) -> Kernel:
        return self.kernels[name]

    def fresh(self, name: str) -> Kernel:
        """Another kernel of function `name`: the same code, buffers of its own (one per
        thread where threads call one function concurrently)."""
        k = self.kernels[name]
        if isinstance(k, _NativeKernel):
            code = getattr(k, "_successor", k)  # the optimised build, once it is in place
            return _NativeKernel(code._signature, code._lib, code._loaded)
        return _CasadiKernel(k._fn)  # type: ignore[attr-defined]

    def start_upgrade(self, builder) -> None:
        """Build the optimised library with `builder()` in a daemon thread, then let every
        kernel run its optimised code on its own buffers (each level computes the same numbers,
        so a solve that spans the swap is unaffected). A failed build leaves the fast one."""

        def run() -> None:
            try:
                better = builder()
            except Exception as e:  # the fast kernels stay: they are correct, only slower
                log.warning("kernel cache: the optimised build failed, kept %s: %s", self.level, e)
                return
            for name, kernel in self.kernels.items():
                kernel.adopt(better.kernels[name])  # type: ignore[attr-defined]
            self.path, self.size_bytes = better.path, better.size_bytes
            self.optimise_seconds, self.level = better.compile_seconds, better.level

        self._upgrade = threading.Thread(target=run, name="graphmpc-kernel-optimise", daemon=True)
        self._upgrade.start()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for a background optimised build (if any) to be in place; False on timeout."""
        if self._upgrade is None:
            return True
        self._upgrade.join(timeout)
        return not self._upgrade.is_alive()


def default_cache_dir() -> Path:
    """GRAPHMPC_CACHE_DIR, else $XDG_CACHE_HOME/graphmpc/kernels, else ~/.cache/graphmpc/kernels."""
    if env := os.environ.get("GRAPHMPC_CACHE_DIR"):
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "graphmpc" / "kernels"


def optimisation_flags() -> tuple[str, ...]:
    """The compiler flags: GRAPHMPC_KERNEL_OPT's level (default -O3) and those every build needs.

    Read at each build, so a process's kernels all use the level set when they were built; the
    level is part of the cache key. A value outside _OPT_LEVELS is an error naming the variable,
    never passed to the compiler (the environment is not a channel for arbitrary flags).
    """
    level = os.environ.get("GRAPHMPC_KERNEL_OPT", "").strip() or _OPT_DEFAULT
    if level not in _OPT_LEVELS:
        raise ValueError(
            f"GRAPHMPC_KERNEL_OPT must be one of {', '.join(_OPT_LEVELS)}, got {level!r}"
        )
    return (level, *_FLAGS)


def _explicit_level() -> bool:
    """True where GRAPHMPC_KERNEL_OPT names a level (then every build uses it, none is fast)."""
    return bool(os.environ.get("GRAPHMPC_KERNEL_OPT", "").strip())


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


class _StaleError(Exception):
    """A cached library that must not be loaded (why, in one line): it is rebuilt."""


def _trusted_dir(cache_dir: Path) -> Path:
    """cache_dir (created 0700) if only this user can write it, else this process's private
    directory, with one warning: a directory others can write could hold their code."""
    try:
        cache_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        reason = _untrusted(os.stat(cache_dir), "directory")
    except OSError as e:
        reason = f"cannot be created or read ({e.strerror})"
    if reason is None:
        return cache_dir
    global _private
    with _private_lock:
        if _private is None:
            _private = Path(tempfile.mkdtemp(prefix="graphmpc-kernels-"))  # 0700, unique
            # removed at exit (what is loaded stays mapped until then); a killed process
            # leaves it in the temp directory
            atexit.register(shutil.rmtree, _private, True)
            log.warning(
                "kernel cache %s refused: %s; kernels are built in %s for this process",
                cache_dir,
                reason,
                _private,
            )
        return _private


def _untrusted(st: os.stat_result, what: str) -> str | None:
    """Why a cache directory or file with this stat may hold someone else's code, or None."""
    if what == "directory":
        if not stat.S_ISDIR(st.st_mode):
            return "not a directory"
    elif not stat.S_ISREG(st.st_mode):
        return f"{what}: not a regular file"
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        return f"{what} owned by uid {st.st_uid}, not this user ({os.geteuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"{what} writable by group or others (mode {stat.S_IMODE(st.st_mode):04o})"
    return None


def _file_digest(f) -> str:
    h = hashlib.sha256()
    for chunk in iter(lambda: f.read(1 << 20), b""):
        h.update(chunk)
    return h.hexdigest()


def _read_digest(path: Path) -> tuple[str, int]:
    """(sha256 hex, size) from the digest file beside a library; _StaleError if unusable."""
    side = path.with_name(path.name + _DIGEST)
    try:
        fd = os.open(side, _OPEN_FLAGS)
    except FileNotFoundError:
        raise _StaleError("no digest file beside it") from None
    except OSError as e:
        raise _StaleError(f"its digest file cannot be read ({e.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        if reason := _untrusted(os.fstat(f.fileno()), "digest file"):
            raise _StaleError(reason)
        words = f.read(300).decode("ascii", "replace").split()
    if len(words) != 4 or words[0] != _DIGEST_TAG or not words[3].isdigit():
        raise _StaleError("its digest file is malformed")
    if words[1] != path.stem:
        raise _StaleError(f"its digest file is that of another kernel ({words[1][:12]}...)")
    return words[2], int(words[3])


def _verify(path: Path) -> bool:
    """True: the library may be loaded; False: there is none. _StaleError: one that must not be."""
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except FileNotFoundError:
        return False
    except OSError as e:  # ELOOP: a symbolic link
        raise _StaleError(f"cannot be opened as a plain file ({e.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if reason := _untrusted(st, "file"):
            raise _StaleError(reason)
        digest, size = _read_digest(path)
        if st.st_size != size:
            raise _StaleError(f"{st.st_size} bytes where its digest file says {size}")
        if _file_digest(f) != digest:
            raise _StaleError("its content does not match its sha256 digest")
    return True


def _discard(path: Path) -> None:
    for p in (path, path.with_name(path.name + _DIGEST)):
        try:
            p.unlink(missing_ok=True)
        except OSError as e:
            log.debug("kernel cache: cannot remove %s: %s", p, e)


def _compile(
    cc: list[str], flags: tuple[str, ...], src: list[Path], out: Path, background: bool = False
) -> float:
    """Compile the units `src` (in parallel, one compiler each; `background`: one after the
    other at nice +10), link them into out and write its digest beside it, each by an atomic
    rename (concurrent builders each write private temp files; a reader between the renames
    sees a mismatch, which is stale, never an unverified load)."""
    token = f"{os.getpid()}.{secrets.token_hex(4)}.tmp"
    tmp = out.with_name(f"{out.name}.{token}")
    side_tmp = out.with_name(f"{out.name}{_DIGEST}.{token}")
    if len(src) == 1:  # one unit: compiled and linked in one step
        steps = [[[*cc, *flags, "-o", str(tmp), str(src[0]), "-lm"]]]
    else:  # every unit to an object file, then one link
        objects = [s.with_suffix(".o") for s in src]
        unit_flags = [f for f in flags if f != "-shared"]
        compiles = [
            [*cc, *unit_flags, "-c", "-o", str(o), str(s)]
            for s, o in zip(src, objects, strict=True)
        ]
        steps = [compiles, [[*cc, *flags, "-o", str(tmp), *map(str, objects), "-lm"]]]
    try:
        t0 = time.perf_counter()
        at_once = 1 if background else compile_jobs()
        for commands in steps:
            for i in range(0, len(commands), at_once):
                _run_compilers(cc, commands[i : i + at_once], _BACKGROUND_NICE if background else 0)
        seconds = time.perf_counter() - t0
        os.chmod(tmp, 0o700)  # the compiler's mode follows the umask
        with open(tmp, "rb") as f:
            digest = _file_digest(f)
        size = tmp.stat().st_size
        fd = os.open(side_tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{_DIGEST_TAG} {out.stem} {digest} {size}\n")
        os.replace(tmp, out)
        os.replace(side_tmp, out.with_name(out.name + _DIGEST))
        return seconds
    finally:
        tmp.unlink(missing_ok=True)
        side_tmp.unlink(missing_ok=True)


def _run_compilers(cc: list[str], commands: list[list[str]], nice: int = 0) -> None:
    """Run `commands` at once (`nice`: that much lower priority) and wait for all;
    RuntimeError naming the first that failed."""
    procs = []
    niceness = (lambda: os.nice(nice)) if nice and hasattr(os, "nice") else None
    try:
        for cmd in commands:
            try:
                proc = subprocess.Popen(
                    cmd,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    preexec_fn=niceness,  # noqa: PLW1509 - only os.nice, before exec
                    # its own process group: killing it ends gcc's cc1 too, which outlived a
                    # killed `cc` as an orphan (a fleet's vehicle stopping mid -O3 build). Not
                    # its own session: under Linux's autogroup scheduling a session is a group
                    # of its own, weighed as one against all of ours whatever its nice (a
                    # nice-19 setsid busy loop took 93% of a core from two nice-0 ones; 0.7 %
                    # in our session), so the lower priority held only inside our session
                    process_group=0,
                )
            except OSError as e:
                raise RuntimeError(f"could not run C compiler {cc[0]}: {e}") from e
            with _compilers_lock:
                _compilers.add(proc)
            procs.append((cmd, proc))
        failed = None
        for cmd, proc in procs:
            stdout, stderr = proc.communicate()
            if proc.returncode != 0 and failed is None:
                failed = (cmd, proc.returncode, (stderr or stdout).strip()[-2000:])
        if failed is not None:
            cmd, code, tail = failed
            msg = f"compiling factor kernels failed (exit {code}): {shlex.join(cmd)}"
            raise RuntimeError(f"{msg}\n{tail}")
    finally:
        for _, proc in procs:
            _kill(proc)
            with _compilers_lock:
                _compilers.discard(proc)


def _kill(proc: subprocess.Popen) -> None:
    """End a compiler we started and everything it started (its process group)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


# compilers running now (a background optimised build may be one when the process exits):
# ended at exit, so no build outlives the process that started it
_compilers: set[subprocess.Popen] = set()
_compilers_lock = threading.Lock()


@atexit.register
def _end_compilers() -> None:
    with _compilers_lock:
        running = list(_compilers)
    for proc in running:
        _kill(proc)


def _release(handle: int) -> None:
    """dlclose a library no Kernel uses any more (glibc unmaps it at its last reference)."""
    try:
        from _ctypes import dlclose  # POSIX CPython; absent elsewhere: the library stays
    except ImportError:
        return
    try:
        dlclose(handle)
    except OSError as e:
        log.debug("kernel cache: dlclose: %s", e)


class _Loaded:
    """One dlopen of a library, closed when the last kernel holding this is garbage.

    Not tied to the CDLL object: ctypes' function pointers and the CDLL refer to each other, so
    the CDLL lives until a cyclic GC pass (a swapped-out problem's kernel stayed mapped until
    then); every Kernel holds this instead, which nothing else refers to.
    """

    def __init__(self, handle: int):
        weakref.finalize(self, _release, handle)


def _load(path: Path, fns: list[ca.Function]) -> ctypes.PyDLL:
    """dlopen a verified library and check it has what the kernels call; _StaleError otherwise."""
    try:
        # PyDLL: a call keeps the GIL. A kernel runs for microseconds, and a call that gives the
        # GIL up waits for it back behind every other thread's switch interval: four bridges
        # in one process (graphmpc run ... --mavlink) then took 16 ms median per solve, 222 ms
        # at p99, and missed their 100 ms deadlines (10.6 / 35 ms holding it, Dec 21 02:27)
        lib = ctypes.PyDLL(str(path), mode=_DLOPEN_MODE)
    except OSError as e:
        raise _StaleError(f"dlopen failed: {str(e)[:300]}") from None
    try:
        want = [f"{_SOURCE}_casadi_int_size"]
        want += [n for fn in fns for n in (fn.name(), f"{fn.name()}_work")]
        missing = [n for n in want if _symbol(lib, n) is None]
        if missing:
            names = ", ".join(missing[:3])
            raise _StaleError(f"it lacks {len(missing)} expected symbols ({names})")
        if _symbol(lib, want[0])() != ctypes.sizeof(_CINT):
            raise _StaleError(f"its casadi_int is not {ctypes.sizeof(_CINT)} bytes")
        # every kernel has the same symbol names: only the key built into it tells another
        # problem's library (same names, other sizes: it would write past our buffers) apart
        try:
            key = (ctypes.c_char * (len(path.stem) + 1)).in_dll(lib, _KEY_SYMBOL).value
        except ValueError:
            key = b""
        if key.decode("ascii", "replace") != path.stem:
            raise _StaleError("it was built from other code (its built-in key differs)")
    except BaseException:
        _release(lib._handle)
        raise
    return lib


def _max_cache_bytes() -> int:
    try:
        mb = float(os.environ.get("GRAPHMPC_CACHE_MAX_MB", _MAX_CACHE_MB))
    except ValueError:
        mb = _MAX_CACHE_MB
    return int(max(mb, 0.0) * (1 << 20))  # 0: only the library just built stays


def clean(cache_dir: Path, keep: Path | None = None, limit: int | None = None) -> int:
    """Remove the least recently used libraries (by mtime: a hit touches its library) until the
    directory holds at most `limit` bytes (GRAPHMPC_CACHE_MAX_MB), and temp files a killed
    builder left. Never `keep`; a library removed while another process has it loaded stays
    mapped there (unlink). Returns the bytes removed."""
    limit = _max_cache_bytes() if limit is None else limit
    now, removed = time.time(), 0
    libs: list[tuple[float, int, Path]] = []
    try:
        entries = list(os.scandir(cache_dir))
    except OSError:
        return 0
    for e in entries:
        try:
            st = e.stat(follow_symlinks=False)
        except OSError:
            continue
        if e.name.endswith(".tmp") and now - st.st_mtime > _TMP_MAX_AGE_S:
            Path(e.path).unlink(missing_ok=True)
        elif e.name.endswith(".so.lock") and now - st.st_mtime > _TMP_MAX_AGE_S:
            # a build lock whose library is gone: no builder is waiting on it an hour later
            if not os.path.exists(e.path[: -len(".lock")]):
                Path(e.path).unlink(missing_ok=True)
        elif e.name.endswith(".so"):
            libs.append((st.st_mtime, st.st_size, Path(e.path)))
    total = sum(size for _, size, _ in libs)
    for _, size, path in sorted(libs):
        if total <= limit:
            break
        if keep is not None and path == keep:
            continue
        _discard(path)
        total -= size
        removed += size
    return removed


def _native(
    fns: list[ca.Function],
    cc: list[str],
    cache_dir: Path,
    levels: tuple[str, ...] = (),
    together: Sequence[Sequence[str]] = (),
) -> KernelLibrary:
    """The library of `fns` at the configured level; with `levels` = (fast, optimised): the
    optimised one if it is cached, else the fast one built now and the optimised one built in
    a background thread that then upgrades every kernel in place (KernelLibrary.wait)."""
    cache_dir = _trusted_dir(cache_dir)
    code = _generate(fns, together)
    if not levels:
        return _obtain(fns, code, cc, (*optimisation_flags(),), cache_dir)
    fast, optimised = ((level, *_FLAGS) for level in levels)
    if _verify(_cache_path(code, cc, optimised, cache_dir)):
        return _obtain(fns, code, cc, optimised, cache_dir)
    library = _obtain(fns, code, cc, fast, cache_dir)
    library.start_upgrade(lambda: _obtain(fns, code, cc, optimised, cache_dir, background=True))
    return library


def _generated(fns: list[ca.Function], name: str) -> bytes:
    """The C of `fns` in one file `name`.c (its name prefixes the file's CasADi helpers)."""
    gen = ca.CodeGenerator(f"{name}.c", _CODEGEN)
    for fn in fns:
        gen.add(fn)
    tmp = tempfile.mkdtemp(prefix="graphmpc-kernels-")
    try:
        gen.generate(f"{tmp}{os.sep}")
        return (Path(tmp) / f"{name}.c").read_bytes()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# C bytes per CasADi instruction, and per function for what every function's C carries (its
# sparsity patterns, work sizes, entry points): circle's and the 3-mass chain's large kernels
# measure 25-33 bytes an instruction, a small one 6-16 kB in all
_C_PER_INSTRUCTION = 28
_C_PER_FUNCTION = 8000


def _size(item: list[ca.Function]) -> int:
    """About how many bytes of C `item` generates, from its instruction counts (every function
    it calls counted once, as its C holds each once), without generating it: generating each
    item to measure it doubled the C generation, a GIL-holding CasADi call each (50 ms for one
    large Riccati recursion)."""
    reached: dict[str, ca.Function] = {}
    for fn in item:
        reached[fn.name()] = fn
        for called in fn.find_functions():
            reached.setdefault(called.name(), called)
    size = 0
    for fn in reached.values():
        try:
            size += _C_PER_INSTRUCTION * fn.n_instructions() + _C_PER_FUNCTION
        except RuntimeError:  # a Map has no instructions of its own: its body is counted
            size += _C_PER_FUNCTION
    return size


def _generate(fns: list[ca.Function], together: Sequence[Sequence[str]] = ()) -> list[bytes]:
    """The C of `fns` as up to _UNITS translation units of about equal size (each item's size
    estimated, `_size`, then the largest first into the smallest unit). An item is one
    function, or the functions named together in `together` (one that calls another shares its
    code)."""
    index = {fn.name(): i for i, fn in enumerate(fns)}
    items, placed = [], set()
    for names in together:
        item = [index[n] for n in names if n in index and index[n] not in placed]
        if item:
            items.append(item)
            placed.update(item)
    items += [[i] for i in range(len(fns)) if i not in placed]
    count = min(_UNITS, len(items))
    if count <= 1:
        return [_generated(fns, _SOURCE)]
    sizes = [_size([fns[i] for i in item]) for item in items]
    units: list[list[int]] = [[] for _ in range(count)]
    load = [0] * count
    for k in sorted(range(len(items)), key=lambda k: -sizes[k]):
        j = load.index(min(load))
        units[j] += items[k]
        load[j] += sizes[k]
    names = [_SOURCE] + [f"{_SOURCE}_{j}" for j in range(1, count)]
    return [
        _generated([fns[i] for i in sorted(unit)], name)
        for unit, name in zip(units, names, strict=True)
        if unit
    ]


@contextmanager
def _build_lock(path: Path) -> Iterator[None]:
    """An exclusive flock on `<key>.so.lock` beside the library (processes and threads that
    want the same library build it once: several vehicles of one fleet starting together, a
    background optimised build racing a synchronous one). Where locking is unavailable, the
    builders race as before (atomic renames keep that safe, only slower)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    try:
        fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT | _NOFOLLOW, 0o600)
    except OSError as e:
        log.debug("kernel cache: no build lock for %s: %s", path, e)
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _cache_path(code: list[bytes], cc: list[str], flags: tuple[str, ...], cache_dir: Path) -> Path:
    """Where the library of this C, compiler and flags is cached (the key is their hash)."""
    h = hashlib.sha256(code[0])
    for unit in code[1:]:
        h.update(b"\0graphmpc-unit\0" + unit)
    h.update("\0".join(["", *cc, *flags, "-lm"]).encode())
    return cache_dir / f"{h.hexdigest()}.so"


def _obtain(
    fns: list[ca.Function],
    code: list[bytes],
    cc: list[str],
    flags: tuple[str, ...],
    cache_dir: Path,
    background: bool = False,
) -> KernelLibrary:
    """The library of `code` built with `flags`: loaded from the cache, or compiled into it
    (`background`: one compiler at a time, at a lower priority)."""
    path = _cache_path(code, cc, flags, cache_dir)
    with tempfile.TemporaryDirectory(prefix="graphmpc-kernels-") as tmp:
        src = [Path(tmp) / f"unit{j}.c" for j in range(len(code))]
        for unit, file in zip(code, src, strict=True):
            file.write_bytes(unit)
        # after hashing: the key names the code above it
        with open(src[0], "ab") as f:
            f.write(f'\nconst char {_KEY_SYMBOL}[] = "{path.stem}";\n'.encode())
        seconds, cache_hit = 0.0, False
        with _build_lock(path):  # one builder per library: the others wait, then load it
            for attempt in range(2):
                built = False
                try:
                    cache_hit = _verify(path)
                    if not cache_hit:
                        seconds, built = _compile(cc, flags, src, path, background), True
                    lib = _load(path, fns)
                    break
                except _StaleError as e:
                    if built or attempt:  # what was just built does not load: no retry
                        raise RuntimeError(f"kernel library {path} does not load: {e}") from None
                    log.warning("kernel cache: %s is stale (%s): rebuilding it", path, str(e))
                    _discard(path)
    if cache_hit:
        try:
            os.utime(path)  # most recently used, for clean()
        except OSError:
            pass
    else:
        clean(cache_dir, keep=path)
    loaded = _Loaded(lib._handle)
    kernels: dict[str, Kernel] = {fn.name(): _NativeKernel(fn, lib, loaded) for fn in fns}
    try:
        size = path.stat().st_size
    except OSError:  # another process's clean() removed it meanwhile: it stays mapped here
        size = 0
    return KernelLibrary("native", kernels, path, cache_hit, seconds, size, flags[0])


def build(
    functions: Sequence[ca.Function],
    *,
    backend: Literal["auto", "native", "casadi"] = "auto",
    cache_dir: Path | None = None,
    compiler: str | None = None,
    fast_start: bool = False,
    together: Sequence[Sequence[str]] = (),
) -> KernelLibrary:
    """Kernels for `functions` (unique names). "auto" is native if a C compiler works, else casadi
    with one warning per process; "native" raises RuntimeError instead of falling back.

    `fast_start`, where GRAPHMPC_KERNEL_OPT does not name a level: unless the optimised
    library is cached already, the kernels are built at -O0 (a fifth of -O3's compile time)
    and optimised in the background; `KernelLibrary.wait()` waits for that. `together`: names
    of functions to compile in one translation unit (one calls the other: its code is shared
    there instead of compiled twice)."""
    levels: tuple[str, ...] = ()
    if fast_start and not _explicit_level():
        levels = (_FAST_LEVEL, _OPT_DEFAULT)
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
            where = Path(cache_dir) if cache_dir else default_cache_dir()
            return _native(fns, cc, where, levels, together)
        except (RuntimeError, OSError) as e:
            if backend == "native":
                raise
            reason = str(e).splitlines()[0]
            _warn_once(f"{reason}; factor kernels run in CasADi's virtual machine, slower")
    return KernelLibrary("casadi", {fn.name(): _CasadiKernel(fn) for fn in fns})
