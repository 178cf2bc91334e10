"""Process and port plumbing shared by `graphmpc run`, the benchmarks and the system tests.

It lives in the package (not in bench/ or tests/) because `graphmpc run` needs it and an
installed graphmpc ships neither of those folders. The policy it holds in one place:
- ports are found by binding port 0 on 127.0.0.1 and reading the number back; nothing here ever
  binds another address;
- a process is ended by its own PID (only processes the caller started): SIGTERM, a bounded wait,
  then SIGKILL and another bounded wait, so no caller can hang on a child that ignores SIGTERM.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

LOOPBACK = "127.0.0.1"


class ProcessError(RuntimeError):
    """A child process exited, or did not print what was waited for in time."""


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port of socket type `kind` (TCP by default) on 127.0.0.1 that nobody holds right now."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nobody holds right now (MAVLink links use UDP)."""
    return free_port(socket.SOCK_DGRAM)


def endpoint(port: int, scheme: str = "tcp") -> str:
    """The Zenoh locator of `port` on 127.0.0.1, e.g. tcp/127.0.0.1:7447."""
    return f"{scheme}/{LOOPBACK}:{port}"


def python_cli() -> list[str]:
    """`graphmpc` run by this very interpreter (same venv and sys.path as the caller), whether
    or not the console script is installed."""
    return [sys.executable, "-c", "import sys; from service.cli import main; main(sys.argv[1:])"]


def cli_command() -> list[str]:
    """`graphmpc` as a user runs it: the console script beside this interpreter if installed,
    else python_cli()."""
    exe = Path(sys.executable).parent / "graphmpc"
    return [str(exe)] if exe.exists() else python_cli()


def stop_process(
    proc: subprocess.Popen,
    timeout: float = 10.0,
    kill_timeout: float = 10.0,
    resume: bool = False,
) -> int | None:
    """End a process we started, by its PID: SIGTERM, wait up to `timeout` s, then SIGKILL and
    wait up to `kill_timeout` s. resume=True sends SIGCONT first, for a child a test stopped
    with SIGSTOP (SIGTERM would stay pending on it). Returns the exit code (None if it
    survived even SIGKILL's wait)."""
    if proc.poll() is None:
        if resume:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(kill_timeout)
    return proc.returncode


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of a child started with start_new_session=True and pipes,
    waiting up to `timeout` s; past it, or on any error, SIGKILL its whole process group (its
    own children too: `graphmpc run`'s service and vehicles) and wait up to 10 s more."""
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
    return proc.returncode, out, err


class Proc:
    """A `graphmpc ...` subprocess whose output lines are collected by reader threads.

    stderr follows subprocess: PIPE (the default) collects it in .stderr, STDOUT merges it into
    .stdout, None leaves it on this process's stderr. Reader threads keep the pipes drained, so
    a chatty child never blocks on a full pipe.
    """

    def __init__(
        self,
        args: Sequence[str],
        env: dict[str, str] | None = None,
        cwd: str | Path | None = None,
        stderr: int | None = subprocess.PIPE,
    ) -> None:
        self.args = list(args)
        self.popen = subprocess.Popen(
            cli_command() + self.args,
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            env={**os.environ, **(env or {})},
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._lines = threading.Condition()
        self._pumps = [
            threading.Thread(target=self._pump, args=(stream, sink), daemon=True)
            for stream, sink in ((self.popen.stdout, self.stdout), (self.popen.stderr, self.stderr))
            if stream is not None
        ]
        for t in self._pumps:
            t.start()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def _pump(self, stream: IO[str], sink: list[str]) -> None:
        for line in stream:
            with self._lines:
                sink.append(line.rstrip("\n"))
                self._lines.notify_all()

    def wait_line(self, needle: str, timeout: float = 60.0) -> str:
        """The first stdout line containing needle; ProcessError if the process exits first or
        nothing matches within timeout s."""
        deadline = time.monotonic() + timeout
        with self._lines:
            while True:
                for line in self.stdout:
                    if needle in line:
                        return line
                if self.popen.poll() is not None:
                    self._lines.wait(0.1)  # let the pumps drain
                    raise ProcessError(f"{self.args} exited {self.popen.returncode}: {self.log()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ProcessError(f"{self.args}: no {needle!r} in {timeout} s: {self.log()}")
                self._lines.wait(min(left, 0.5))

    def log(self) -> str:
        """All of stdout and the last 40 stderr lines, for an error message."""
        return "\nstdout:\n" + "\n".join(self.stdout) + "\nstderr:\n" + "\n".join(self.stderr[-40:])

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM, then SIGKILL if it does not exit in timeout s; returns the exit code once
        the readers have collected what it printed last."""
        code = stop_process(self.popen, timeout, kill_timeout=5.0)
        for t in self._pumps:
            t.join(2.0)  # a grandchild holding the pipe open must not block us
        return code
