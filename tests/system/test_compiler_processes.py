"""No C compiler outlives the process whose kernels it builds: a fast start's background -O3
build still running at exit is ended, gcc's cc1 with its driver (before: cc1 lived on, an
orphan, after a fleet's vehicle stopped mid-build)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

CHILD = """
import time
from schemas.load import load_problem
from service.compiler.program import Program
program = Program(load_problem("problems/circle.yaml"))  # usable at -O0; -O3 in the background
time.sleep(1.0)  # its compilers started (the -O3 build of circle takes seconds)
assert not program.library.wait(0.0), "the -O3 build ended before the exit: nothing to test"
print("exiting mid-build", flush=True)
"""


def _compilers_in(tmp: Path) -> list[str]:
    """Command lines of running processes that read files under tmp (the child's TMPDIR)."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if str(tmp) in cmd:
            out.append(cmd)
    return out


def test_a_background_build_ends_with_its_process(tmp_path: Path) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = os.environ | {"TMPDIR": str(tmp), "GRAPHMPC_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("GRAPHMPC_KERNEL_OPT", None)  # the fast start: -O0 now, -O3 in the background
    done = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "exiting mid-build" in done.stdout
    # a killed process group is gone within milliseconds; an orphaned cc1 runs on for the rest
    # of its unit (seconds at -O3), so a short grace tells them apart
    end = time.monotonic() + 0.3
    while (left := _compilers_in(tmp)) and time.monotonic() < end:
        time.sleep(0.02)
    assert not left, left
