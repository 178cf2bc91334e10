"""`graphmpc run`: the one-command demo, as a user runs it (a subprocess)."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from service.processes import endpoint, finish, free_port, python_cli

pytestmark = pytest.mark.timeout(120)
RUN = [*python_cli(), "run"]


def _start(*extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*RUN, "--listen", endpoint(free_port()), "--dashboard-port", "0", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


@pytest.mark.slow  # test_run_any_model.py flies `run --duration` in make test
def test_run_duration_flies_and_exits_cleanly():
    proc = _start("--duration", "8")
    code, out, err = finish(proc, 90)
    print(out)
    assert code == 0, err[-2000:]
    lines = [ln for ln in out.splitlines() if ln.startswith("[sim]")]
    assert len(lines) >= 6, out
    assert "SIMULATOR" in out
    # It took off with PX4's takeoff, then flew the plan in offboard...
    assert any("TAKEOFF" in ln for ln in lines), out
    assert any("| offboard " in ln and "vehicle OFFBOARD" in ln for ln in lines), out + err[-3000:]
    # ...and the end landed it and stopped the bridge.
    assert "landing and shutting down" in out
    assert "stopped" in lines[-1] and "failsafe land" in lines[-1]


def test_run_sigint_lands_and_exits():
    proc = _start("--duration", "60")
    try:
        t0 = time.monotonic()
        seen = ""
        assert proc.stdout is not None
        while time.monotonic() - t0 < 60:
            line = proc.stdout.readline()
            seen += line
            if "vehicle OFFBOARD" in line:
                break
        assert "vehicle OFFBOARD" in seen, seen
        proc.send_signal(signal.SIGINT)  # what Ctrl-C does
        code, out, err = finish(proc, 60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert code in (0, 130), err[-2000:]
    assert "landing and shutting down" in out
    status_lines = [ln for ln in out.splitlines() if ln.startswith("[sim]")]
    assert "failsafe land" in status_lines[-1]


def test_run_rejects_bad_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nmodel: {type: quadrotor, mass: -1}\n")
    code, _, err = finish(_start(str(bad)), 60)
    assert code == 2 and "bad.yaml" in err
