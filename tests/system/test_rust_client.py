"""clients/rust against a live `graphmpc serve`.

The build goes to $GRAPHMPC_CARGO_TARGET (default ~/.cache/graphmpc/cargo-target), outside the
clone, so repeated runs reuse the compiled zenoh crate (the first build takes minutes).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from schemas.load import load_problem
from schemas.messages import ErrorReply, Plan, SolveReply
from tests.system.zenoh_helpers import CIRCLE, ROOT, endpoint

MANIFEST = ROOT / "clients" / "rust" / "Cargo.toml"
X0 = load_problem(CIRCLE).initial_state


def target_dir() -> Path:
    default = Path.home() / ".cache" / "graphmpc" / "cargo-target"
    return Path(os.environ.get("GRAPHMPC_CARGO_TARGET", default)).expanduser()


@pytest.fixture(scope="module")
def binary() -> Path:
    cargo = shutil.which("cargo")
    if cargo is None:
        pytest.skip("cargo is not installed")
    env = {**os.environ, "CARGO_TARGET_DIR": str(target_dir())}
    r = subprocess.run(
        [cargo, "build", "--release", "--locked", "--manifest-path", str(MANIFEST)],
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return target_dir() / "release" / "graphmpc-client"


@pytest.fixture(scope="module")
def port(circle_port):
    return circle_port


def run(binary: Path, port: int, *args: str, stdin: str | None = None):
    return subprocess.run(
        [str(binary), "--connect", endpoint(port), *args],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.timeout(1800)  # the first build compiles zenoh
def test_solve_once(binary, port, tmp_path):
    state = tmp_path / "state.json"
    state.write_text(json.dumps({"state": X0, "t": 0.25}))
    r = run(binary, port, "--instance", "circle", "--state", str(state))
    assert r.returncode == 0, r.stderr
    reply = SolveReply.model_validate_json(r.stdout)
    assert reply.instance == "circle" and reply.t == 0.25
    assert reply.status in ("ok", "converged")
    assert reply.states[0]["p"] == pytest.approx(X0["p"], abs=1e-4)


@pytest.mark.timeout(120)
def test_bare_state_on_stdin(binary, port):
    r = run(
        binary, port, "--instance", "circle", "--state", "-", "--t", "1.5", stdin=json.dumps(X0)
    )
    assert r.returncode == 0, r.stderr
    assert SolveReply.model_validate_json(r.stdout).t == 1.5


@pytest.mark.timeout(120)
def test_errors(binary, port, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**X0, "R": [2.0, 0.0, 0.0, 0.0]}))
    r = run(binary, port, "--instance", "circle", "--state", str(bad))
    assert r.returncode == 2
    err = ErrorReply.model_validate_json(r.stderr.strip().splitlines()[-1])
    assert (err.code, err.path) == ("not_unit_quaternion", "state.R")

    good = tmp_path / "good.json"
    good.write_text(json.dumps(X0))
    r = run(binary, port, "--instance", "nobody", "--state", str(good))
    assert r.returncode == 2
    assert ErrorReply.model_validate_json(r.stderr.strip().splitlines()[-1]).code == (
        "unknown_instance"
    )

    r = run(binary, port, "--state", str(good))
    assert r.returncode == 1 and "--instance" in r.stderr


@pytest.mark.timeout(120)
def test_stream(binary, port, tmp_path):
    state = tmp_path / "state.json"
    state.write_text(json.dumps(X0))
    r = run(
        binary, port, "--instance", "circle", "--state", str(state), "--stream", "5", "--rate", "10"
    )
    assert r.returncode == 0, r.stderr
    plans = [Plan.model_validate_json(line) for line in r.stdout.splitlines()]
    assert plans and plans[-1].seq == 4
    assert [p.seq for p in plans] == sorted(p.seq for p in plans)
    assert plans[-1].t == pytest.approx(0.4)
