"""service/processes.py: loopback ports, the CLI command, ending a child by its PID, Proc."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import pytest

from service.processes import (
    ProcessError,
    endpoint,
    free_port,
    free_udp_port,
    python_cli,
    stop_process,
)
from tests.system.zenoh_helpers import CIRCLE, Proc

pytestmark = pytest.mark.timeout(120)

# A child that ignores SIGTERM: only SIGKILL ends it.
STUBBORN = (
    "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
    "print('up', flush=True); time.sleep(60)"
)


def _child(code: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    return proc


def test_free_ports_are_on_loopback_and_free():
    for kind, port in ((socket.SOCK_STREAM, free_port()), (socket.SOCK_DGRAM, free_udp_port())):
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", port))  # nobody holds it
    assert endpoint(7447) == "tcp/127.0.0.1:7447"
    assert endpoint(7447, "tls") == "tls/127.0.0.1:7447"


def test_stop_process_kills_a_child_that_ignores_sigterm():
    proc = _child(STUBBORN)
    assert stop_process(proc, timeout=0.5) == -signal.SIGKILL
    assert stop_process(proc) == -signal.SIGKILL  # a second stop is a no-op


def test_stop_process_resumes_a_stopped_child_so_sigterm_ends_it():
    proc = _child("import time; print('up', flush=True); time.sleep(60)")
    os.kill(proc.pid, signal.SIGSTOP)
    assert stop_process(proc, timeout=10.0, resume=True) == -signal.SIGTERM


def test_python_cli_runs_graphmpc_in_this_interpreter():
    out = subprocess.run([*python_cli(), "check", str(CIRCLE)], capture_output=True, text=True)
    assert python_cli()[0] == sys.executable
    assert out.returncode == 0, out.stderr


def test_proc_collects_lines_and_reports_an_early_exit():
    proc = Proc(["check", str(CIRCLE)])
    try:
        with pytest.raises(ProcessError, match="exited 0"):
            proc.wait_line("a line check never prints", timeout=60)
        assert proc.stop() == 0
        assert any("circle" in line for line in proc.stdout), proc.log()
    finally:
        proc.stop()
