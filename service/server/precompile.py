"""Check, parse and test-compile a swapped-in problem in a child process, under time and memory
limits.

Why a child: parsing YAML (about 6 us per byte, even with libyaml) and compiling (CasADi
expressions, the native kernel's C compiler run) hold the GIL for their Python part, so done in
the service's process they would starve a bridge flying an instance of that process (issue 14),
and a thread cannot be stopped when it runs too long. The child runs at a lower CPU priority, is
killed (with its compiler) at `compile_timeout_s`, and leaves the native kernel in the shared
cache, so the service's own compile afterwards is a cache hit: dlopen plus building the graph
(tens of ms for circle.yaml).

    python -m service.server.precompile LIMITS_JSON < problem.yaml   # one JSON line on stdout
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from schemas.load import ProblemError
from service.errors import InputError
from service.server.limits import Limits

NICE = 10  # checks below the service's threads; the compile then runs at nice 19


def precompile(yaml_text: str, limits: Limits) -> dict:
    """Compile in a child; its report {"factors", "seconds"}, or InputError/ProblemError."""
    argv = [sys.executable, "-m", "service.server.precompile", limits.model_dump_json()]
    start = time.monotonic()
    proc = subprocess.Popen(
        argv,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        # its own process group, so a timeout kills the compiler too; in our session, or its
        # low priority would count only inside a scheduling group of its own (autogroup)
        process_group=0,
    )
    try:
        out, err = proc.communicate(yaml_text.encode(), timeout=limits.compile_timeout_s)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        raise InputError(
            "compile_timeout",
            f"compiling took longer than compile_timeout_s = {limits.compile_timeout_s:g} s",
            None,
        ) from None
    finally:
        if proc.poll() is None:
            _kill_group(proc)
    line = out.decode("utf-8", "replace").strip().splitlines()[-1:] or [""]
    try:
        report = json.loads(line[0])
    except json.JSONDecodeError:
        tail = err.decode("utf-8", "replace").strip().splitlines()[-1:] or ["no output"]
        if proc.returncode in (-signal.SIGKILL, -signal.SIGSEGV) or "MemoryError" in tail[0]:
            raise InputError(
                "limit_exceeded",
                f"compiling exceeded compile_memory_mb = {limits.compile_memory_mb} "
                f"(exit {proc.returncode}: {tail[0][:200]})",
                None,
            ) from None
        raise RuntimeError(f"precompile exited {proc.returncode}: {tail[0][:500]}") from None
    if report.get("ok"):
        report["wall_s"] = time.monotonic() - start
        return report
    if "lines" in report:
        raise ProblemError("problem", report["lines"])
    raise InputError(report["code"], report["message"], report.get("path"))


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()


def _child(limits_json: str) -> dict:
    import resource

    limits = Limits.model_validate_json(limits_json)
    cap = limits.compile_memory_mb << 20
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    os.nice(NICE)  # the checks: bounded by max_swap_bytes, and answered within a second
    from schemas.load import parse_problem

    text = sys.stdin.buffer.read().decode("utf-8")
    start = time.perf_counter()
    try:
        limits.check_yaml(text)
        problem = parse_problem(text, source="problem")
        limits.check_problem(problem)
        # the compile at the lowest nice (its C compiler inherits it): the service's threads
        # come first. Not SCHED_IDLE: that starved it behind any nice-19 work on a busy machine
        # (a swap test beside the suite's niced unit run and a busy core: 23 s against 11 s)
        try:
            os.nice(19 - NICE)
        except (AttributeError, OSError):
            pass
        try:
            from service.solver import Solver
        except ImportError as e:
            # these imports work in the service (it has them loaded): here only the address
            # space limit makes a native library's initialisation fail
            raise MemoryError(f"{type(e).__name__}: {e}") from None

        solver = Solver(limits.with_deadline(problem))
        limits.check_graph(len(solver.factor_names))
    except ProblemError as e:
        return {"ok": False, "lines": e.lines}
    except InputError as e:
        return {"ok": False, "code": e.code, "message": e.message, "path": e.path}
    except (ValueError, TypeError, KeyError, RuntimeError) as e:
        if "bad_alloc" not in str(e):  # C++ out of memory comes back as a RuntimeError
            return {"ok": False, "lines": [f"cannot compile: {e}"]}
        return {
            "ok": False,
            "code": "limit_exceeded",
            "message": f"compiling exceeded compile_memory_mb = {limits.compile_memory_mb}",
        }
    except MemoryError as e:
        return {
            "ok": False,
            "code": "limit_exceeded",
            "message": f"compiling exceeded compile_memory_mb = {limits.compile_memory_mb}"
            + (f" ({e})" if str(e) else ""),
        }
    return {"ok": True, "factors": len(solver.factor_names), "seconds": time.perf_counter() - start}


if __name__ == "__main__":
    print(json.dumps(_child(sys.argv[1])), flush=True)
