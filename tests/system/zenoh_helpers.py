"""Fixtures for tests that run real Zenoh sessions: free ports and `graphmpc` subprocesses.

Every process is started here and killed here by its PID; only 127.0.0.1 is used.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = ROOT / "problems"
CIRCLE = PROBLEMS / "circle.yaml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def graphmpc_command() -> list[str]:
    exe = Path(sys.executable).parent / "graphmpc"
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "from service.cli import main; main()"]


class Proc:
    """A `graphmpc ...` subprocess whose stdout/stderr are collected by reader threads."""

    def __init__(self, args: Sequence[str], env: dict[str, str] | None = None):
        self.args = list(args)
        self.popen = subprocess.Popen(
            graphmpc_command() + self.args,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **(env or {})},
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._lines = threading.Condition()
        for stream, sink in ((self.popen.stdout, self.stdout), (self.popen.stderr, self.stderr)):
            threading.Thread(target=self._pump, args=(stream, sink), daemon=True).start()

    def _pump(self, stream, sink: list[str]) -> None:
        for line in stream:
            with self._lines:
                sink.append(line.rstrip("\n"))
                self._lines.notify_all()

    def wait_line(self, needle: str, timeout: float = 60.0) -> str:
        """The first stdout line containing needle; AssertionError if the process dies first."""
        deadline = time.monotonic() + timeout
        with self._lines:
            while True:
                for line in self.stdout:
                    if needle in line:
                        return line
                if self.popen.poll() is not None:
                    time.sleep(0.1)  # let the pumps drain
                    raise AssertionError(
                        f"{self.args} exited {self.popen.returncode}: {self.log()}"
                    )
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"{self.args}: no {needle!r} in {timeout} s: {self.log()}")
                self._lines.wait(min(left, 0.5))

    def log(self) -> str:
        return "\nstdout:\n" + "\n".join(self.stdout) + "\nstderr:\n" + "\n".join(self.stderr[-40:])

    def stop(self, timeout: float = 15.0) -> int:
        """SIGTERM, then SIGKILL if it does not exit; returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        return self.popen.returncode


@contextmanager
def serve(*args: str, ready: Sequence[str] = ("ready",), timeout: float = 90.0) -> Iterator[Proc]:
    """`graphmpc serve ARGS`, yielded once each `ready` needle appeared on stdout."""
    proc = Proc(["serve", *args])
    try:
        for needle in ready:
            proc.wait_line(needle, timeout)
        yield proc
    finally:
        proc.stop()


@contextmanager
def router(port: int, timeout: float = 60.0) -> Iterator[Proc]:
    proc = Proc(["router", "--listen", endpoint(port)])
    try:
        proc.wait_line("ready", timeout)
        yield proc
    finally:
        proc.stop()


def same_solution(a, b, tol: float = 1e-9) -> bool:
    """Equal status, states and controls within tol (solve_ms differs run to run)."""
    if a.status != b.status or len(a.states) != len(b.states):
        return False
    for xa, xb in zip(a.states + a.controls, b.states + b.controls, strict=True):
        for name in xa:
            if any(abs(p - q) > tol for p, q in zip(xa[name], xb[name], strict=True)):
                return False
    return True
