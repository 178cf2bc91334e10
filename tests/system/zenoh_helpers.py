"""Fixtures for tests that run real Zenoh sessions: free ports and `graphmpc` subprocesses.

Every process is started here and killed here by its PID; only 127.0.0.1 is used. The port and
process plumbing itself is service/processes.py, shared with `graphmpc run` and bench/.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from service import processes
from service.processes import endpoint as endpoint  # re-exported: the tests import them here
from service.processes import free_port as free_port

if TYPE_CHECKING:
    from clients import Client

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = ROOT / "problems"
CIRCLE = PROBLEMS / "circle.yaml"
graphmpc_command = processes.cli_command


class Proc(processes.Proc):
    """A `graphmpc ...` subprocess run from the repository root (service.processes.Proc)."""

    def __init__(
        self,
        args: Sequence[str],
        env: dict[str, str] | None = None,
        stderr: int | None = subprocess.PIPE,
    ) -> None:
        super().__init__(args, env=env, cwd=ROOT, stderr=stderr)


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
def connected(port: int, *instances: str, timeout: float = 20.0) -> Iterator[Client]:
    """A clients.Client on 127.0.0.1:port (reply timeout `timeout` s), yielded once each named
    instance is alive; closed on exit."""
    from clients import Client

    with Client(endpoint(port), timeout=timeout) as c:
        for name in instances:
            c.wait_for(name)
        yield c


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
