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


def test_a_background_build_runs_in_our_session_at_a_lower_priority(tmp_path: Path) -> None:
    """Its compilers have a process group of their own (killed together) but not a session:
    under Linux's autogroup scheduling a session is weighed as one group against all of ours,
    whatever its nice, so a setsid compiler took a full core from the real-time threads."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = os.environ | {"TMPDIR": str(tmp), "GRAPHMPC_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("GRAPHMPC_KERNEL_OPT", None)
    child = subprocess.Popen([sys.executable, "-c", CHILD], env=env, stdout=subprocess.PIPE)
    seen: dict[int, tuple[int, int, int]] = {}  # compiler pid -> (session, group, nice)
    try:
        end = time.monotonic() + 60
        while (
            child.poll() is None and time.monotonic() < end and not any(s[2] for s in seen.values())
        ):
            for pid in os.listdir("/proc"):
                try:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
                    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                if str(tmp).encode() in cmd and int(pid) != child.pid:
                    seen[int(pid)] = (int(stat[3]), int(stat[2]), int(stat[16]))
            time.sleep(0.02)
    finally:
        child.communicate(timeout=120)
    # the -O0 build's (and the groups' numeric paths') at our priority, the -O3 one's niced
    assert any(nice > 0 for _, _, nice in seen.values()), f"no niced background build: {seen}"
    for session, group, _ in seen.values():
        assert session == os.getsid(0) and group != os.getpgid(0), seen
