"""clients/rust against a live `graphmpc serve`, plain and `--secure` (mutual TLS + ACL).

The build goes to $GRAPHMPC_CARGO_TARGET (default ~/.cache/graphmpc/cargo-target), outside the
clone, so repeated runs reuse the compiled zenoh crate (the first build takes minutes).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from schemas.load import load_problem
from schemas.messages import ErrorReply, Plan, SolveReply
from service.commands.certs import make_certs
from tests.system.zenoh_helpers import CIRCLE, ROOT, Proc, endpoint, free_port, serve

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
    # --detail first_control: the reply carries u_0 only
    r = run(
        binary, port, "--instance", "circle", "--state", str(state), "--detail", "first_control"
    )
    assert r.returncode == 0, r.stderr
    first = SolveReply.model_validate_json(r.stdout)
    assert (first.detail, len(first.controls), first.states, first.residuals) == (
        "first_control",
        1,
        [],
        {},
    )
    r = run(binary, port, "--instance", "circle", "--state", str(state), "--detail", "most")
    assert r.returncode == 1 and "--detail must be one of" in r.stderr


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


# ------------------------------------------------------------------- secured service (issue 11)


def tls(port: int) -> str:
    return f"tls/127.0.0.1:{port}"


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """`graphmpc certs DIR` run as a user would (the CLI)."""
    d = tmp_path_factory.mktemp("certs")
    proc = Proc(["certs", str(d)])
    assert proc.popen.wait(60) == 0, proc.log()
    return d


@pytest.fixture(scope="module")
def secure_port(certs):
    p = free_port()
    with serve(str(CIRCLE), "--secure", str(certs), "--listen", tls(p)):
        yield p


def run_secure(binary: Path, *args: str, timeout: float = 60):
    return subprocess.run([str(binary), *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def state_file(tmp_path) -> Path:
    state = tmp_path / "state.json"
    state.write_text(json.dumps({"state": X0, "t": 0.0}))
    return state


@pytest.mark.timeout(1800)  # the first build compiles zenoh
def test_secure_planner_solves_and_streams(binary, certs, secure_port, state_file):
    common = ["--connect", tls(secure_port), "--secure", str(certs), "--instance", "circle"]
    r = run_secure(binary, *common, "--state", str(state_file))  # --role planner is the default
    assert r.returncode == 0, r.stderr
    reply = SolveReply.model_validate_json(r.stdout)
    assert reply.instance == "circle" and reply.status in ("ok", "converged")

    r = run_secure(
        binary, *common, "--role", "operator", "--state", str(state_file), "--stream", "3"
    )
    assert r.returncode == 0, r.stderr
    assert [Plan.model_validate_json(line).seq for line in r.stdout.splitlines()][-1] == 2


@pytest.mark.timeout(120)
def test_secure_viewer_solve_is_dropped_with_a_clear_message(
    binary, certs, secure_port, state_file
):
    args = ["--connect", tls(secure_port), "--secure", str(certs), "--role", "viewer"]
    start = time.monotonic()
    r = run_secure(
        binary, *args, "--instance", "circle", "--state", str(state_file), "--timeout", "2"
    )
    elapsed = time.monotonic() - start
    # Zenoh's ACL drops the query without a reply: the binary says so, within its timeout (plus
    # the 2 s alive check), and that the instance is alive (a viewer may see the alive token).
    assert r.returncode == 3, r.stderr
    assert r.stdout == "" and elapsed < 15
    assert "no reply from graphmpc/@v1/circle/solve" in r.stderr
    assert "it is alive" in r.stderr and "role viewer may not query solve" in r.stderr

    r = run_secure(binary, *args, "--instance", "circle", "--state", str(state_file),
                   "--stream", "3", "--timeout", "2")  # fmt: skip
    assert r.returncode == 3 and r.stdout == ""
    assert "received 0 plans" in r.stderr and "role viewer may not put state" in r.stderr


@pytest.mark.timeout(120)
def test_secure_service_gives_nothing_without_certificates(
    binary, certs, secure_port, state_file, tmp_path
):
    solve = ["--instance", "circle", "--state", str(state_file), "--timeout", "2"]
    # Plain TCP to the TLS port, and TLS without a client certificate (nor our CA): no session.
    for connect in (endpoint(secure_port), tls(secure_port)):
        r = run_secure(binary, "--connect", connect, *solve)
        assert r.returncode == 1 and r.stdout == "", (connect, r.stderr)
        assert "cannot open a zenoh session" in r.stderr
    assert "a secured service needs --secure DIR" in r.stderr  # the tls/ one says why
    # The right role name from another CA, trusting our CA: the service's mutual TLS refuses it.
    make_certs(tmp_path / "other")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "ca.pem").write_bytes((certs / "ca.pem").read_bytes())
    for name in ("operator.pem", "operator.key"):
        (mixed / name).write_bytes((tmp_path / "other" / name).read_bytes())
    r = run_secure(binary, "--connect", tls(secure_port), "--secure", str(mixed),
                   "--role", "operator", *solve)  # fmt: skip
    assert r.returncode == 1 and r.stdout == "", r.stderr
    assert "cannot open a zenoh session" in r.stderr
    # A certificate directory without the role's files is refused before connecting, by name.
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "ca.pem").write_bytes((certs / "ca.pem").read_bytes())
    r = run_secure(binary, "--connect", tls(secure_port), "--secure", str(partial), *solve)
    assert r.returncode == 1 and "planner.pem is missing" in r.stderr
    # --secure with a plain endpoint would be a way round the certificates.
    r = run_secure(binary, "--connect", endpoint(secure_port), "--secure", str(certs), *solve)
    assert r.returncode == 1 and "is not TLS" in r.stderr
    r = run_secure(binary, "--secure", str(certs), "--role", "admin", *solve)
    assert r.returncode == 1 and "--role must be one of viewer, planner, operator" in r.stderr
    # The service kept serving throughout.
    r = run_secure(binary, "--connect", tls(secure_port), "--secure", str(certs), *solve)
    assert r.returncode == 0, r.stderr
