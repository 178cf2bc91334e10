"""Who may fly the vehicle (issue 11): real mutual-TLS sessions against `graphmpc serve --secure`.

The certificates come from `graphmpc certs`; the service is a subprocess. Every denial is checked
twice: the Python client refuses before sending (DeniedError), and a raw zenoh session that skips
that check gets nothing from the service (its access control drops the message), which is what a
client in any other language sees. The service keeps serving throughout.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from clients import Client, DeniedError, GraphmpcError
from schemas.keys import ALIVE, PLAN, SOLVE, STATE, SWAP, key
from schemas.keys import PROBLEM as READ
from schemas.load import load_problem
from schemas.messages import ProblemInfo, ProblemSwap, SolveReply, SolveRequest, StateUpdate
from schemas.session import ConfigError, allowed, open_session, zenoh_config
from service.commands.certs import make_certs
from service.server import Service
from tests.system.zenoh_helpers import CIRCLE, Proc, endpoint, free_port, same_solution, serve

pytestmark = pytest.mark.timeout(240)

CIRCLE_PROBLEM = load_problem(CIRCLE)
X0 = CIRCLE_PROBLEM.initial_state
YAML = CIRCLE.read_text()
SOLVE_BODY = SolveRequest(state=X0, t=0.0).model_dump_json(exclude_none=True).encode()


def tls(port: int) -> str:
    return endpoint(port, "tls")


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """`graphmpc certs DIR --host 127.0.0.2` run as a user would (the CLI, not the library)."""
    d = tmp_path_factory.mktemp("certs")
    proc = Proc(["certs", str(d), "--host", "127.0.0.2"])
    assert proc.popen.wait(60) == 0, proc.log()
    return d


@pytest.fixture(scope="module")
def other_pki(tmp_path_factory) -> Path:
    """A second CA with its own operator certificate: the right name, the wrong issuer."""
    d = tmp_path_factory.mktemp("other")
    make_certs(d)
    return d


@pytest.fixture(scope="module")
def port(certs) -> int:
    p = free_port()
    with serve(str(CIRCLE), "--secure", str(certs), "--listen", tls(p), "--log", "info") as proc:
        proc.port = p
        yield p


def raw(certs: Path, port: int, role: str) -> zenoh.Session:
    """A plain zenoh session with a role's certificate and no client-side checks."""
    return open_session(
        zenoh_config(mode="client", listen=[], connect=[tls(port)], secure=certs, role=role)
    )


def replies(session: zenoh.Session, suffix: str, payload: bytes | None, timeout: float = 2.0):
    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    return list(session.get(key("circle", suffix), **kwargs))


def ok_payloads(rs) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in rs if r.ok is not None]


# ------------------------------------------------------------------------------ certificates


def test_certs_makes_a_ca_a_service_and_one_certificate_per_role(certs):
    def subject(pem: str) -> str:
        out = subprocess.run(
            ["openssl", "x509", "-in", str(certs / pem), "-noout", "-subject", "-ext",
             "subjectAltName"],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        return out.stdout

    for role in ("viewer", "planner", "operator"):
        assert f"CN = {role}" in subject(f"{role}.pem") or f"CN={role}" in subject(f"{role}.pem")
        assert (certs / f"{role}.key").stat().st_mode & 0o077 == 0  # keys readable by owner only
    san = subject("service.pem")
    assert "DNS:localhost" in san and "IP Address:127.0.0.1" in san and "127.0.0.2" in san
    check = subprocess.run(
        ["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / "operator.pem")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert check.returncode == 0, check.stderr


def test_certs_refuses_to_overwrite_and_a_missing_file_is_named(certs, tmp_path):
    proc = Proc(["certs", str(certs)])
    assert proc.popen.wait(60) == 2
    assert "exists" in "\n".join(proc.stderr)
    (tmp_path / "ca.pem").write_bytes((certs / "ca.pem").read_bytes())
    with pytest.raises(ConfigError, match="planner.pem is missing"):
        zenoh_config(mode="client", connect=[tls(1)], secure=tmp_path, role="planner")


def test_secure_refuses_plain_tcp_endpoints(certs):
    with pytest.raises(ConfigError, match="not TLS"):
        zenoh_config(mode="peer", listen=["tcp/127.0.0.1:7447"], secure=certs)
    with pytest.raises(ConfigError, match="not TLS"):
        zenoh_config(mode="client", connect=["tcp/127.0.0.1:7447"], secure=certs, role="viewer")


# ------------------------------------------------------------------ no or a wrong certificate


def _gets_nothing(config: zenoh.Config) -> None:
    """Either the session cannot open (TLS refused) or it sees no instance and no reply."""
    try:
        s = open_session(config)
    except ConfigError:
        return
    try:
        assert not [r for r in s.liveliness().get(key("*", ALIVE), timeout=1.5) if r.ok]
        assert not ok_payloads(replies(s, READ, None, timeout=1.5))
        assert not ok_payloads(replies(s, SOLVE, SOLVE_BODY, timeout=1.5))
    finally:
        s.close()


def test_a_plain_tcp_client_gets_nothing(port):
    config = zenoh_config(mode="client", listen=[], connect=[endpoint(port)])
    _gets_nothing(config)


def test_tls_without_a_client_certificate_gets_nothing(certs, port):
    config = zenoh_config(mode="client", listen=[], connect=[tls(port)])
    config.insert_json5(
        "transport/link/tls", json.dumps({"root_ca_certificate": str(certs / "ca.pem")})
    )
    _gets_nothing(config)


def test_a_certificate_from_another_ca_gets_nothing(other_pki, certs, port):
    # trusts the service (our CA) but presents an operator certificate the service never issued
    config = zenoh_config(
        mode="client", listen=[], connect=[tls(port)], secure=other_pki, role="operator"
    )
    config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
    _gets_nothing(config)


def test_a_certificate_of_our_ca_with_no_role_gets_nothing(certs, port, tmp_path):
    # signed by the right CA, common name "intruder": the ACL's default is deny
    def ssl(*argv: str) -> None:
        subprocess.run(["openssl", *argv], check=True, capture_output=True, cwd=tmp_path)

    ssl(
        "genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", "intruder.key"
    )
    ssl("req", "-new", "-key", "intruder.key", "-subj", "/CN=intruder", "-out", "i.csr")
    (tmp_path / "ext").write_text("extendedKeyUsage=clientAuth\n")
    ssl("x509", "-req", "-in", "i.csr", "-CA", str(certs / "ca.pem"), "-CAkey",
        str(certs / "ca.key"), "-CAcreateserial", "-CAserial", "ca.srl", "-days", "1",
        "-extfile", "ext", "-out", "intruder.pem")  # fmt: skip
    (tmp_path / "ca.pem").write_bytes((certs / "ca.pem").read_bytes())
    config = zenoh_config(mode="client", listen=[], connect=[tls(port)])
    config.insert_json5(
        "transport/link/tls",
        json.dumps(
            {
                "root_ca_certificate": str(tmp_path / "ca.pem"),
                "connect_certificate": str(tmp_path / "intruder.pem"),
                "connect_private_key": str(tmp_path / "intruder.key"),
            }
        ),
    )
    _gets_nothing(config)


# ---------------------------------------------------------------------------------- roles


def test_a_viewer_reads_and_watches_but_cannot_solve_put_state_or_swap(certs, port):
    with (
        Client(tls(port), secure=str(certs), role="viewer", timeout=10) as viewer,
        Client(tls(port), secure=str(certs), role="planner", timeout=10) as planner,
    ):
        viewer.wait_for("circle")
        assert viewer.instances() == ["circle"]
        assert viewer.get_problem("circle").yaml == YAML
        # and whom it hears (a circle hears nobody): a viewer's read, through the ACL
        report = viewer.get_neighbours("circle")
        assert report.instance == "circle" and not report.listening and report.neighbours == []
        plans = []
        got = threading.Event()
        with viewer.subscribe_plan("circle", lambda p: (plans.append(p.seq), got.set())):
            time.sleep(0.3)
            planner.solve("circle", X0)  # the planner's solve reaches the viewer as a plan
            assert got.wait(10), "the viewer saw no plan"
        for call in (
            lambda: viewer.solve("circle", X0),
            lambda: viewer.swap_problem("circle", YAML),
            lambda: viewer.stream_state("circle"),
            lambda: viewer.set_obstacles("circle", [{"name": "x", "position": [0, 0, 0]}]),
        ):
            with pytest.raises(DeniedError) as e:
                call()
            assert e.value.code == "denied" and "role viewer may not" in e.value.message

    # the service enforces it, not the client: a raw viewer session gets no reply and no plan
    s, watcher = raw(certs, port, "viewer"), raw(certs, port, "operator")
    try:
        seqs: list[int] = []
        sub = watcher.declare_subscriber(
            key("circle", PLAN), lambda smp: seqs.append(json.loads(smp.payload.to_bytes())["seq"])
        )
        time.sleep(0.3)
        assert replies(s, SOLVE, SOLVE_BODY) == [] or not ok_payloads(replies(s, SOLVE, SOLVE_BODY))
        swap = ProblemSwap(yaml=YAML.replace("steps: 20", "steps: 12")).model_dump_json()
        assert not ok_payloads(replies(s, SWAP, swap.encode()))
        state = StateUpdate(state=X0, t=0.0, seq=4242).model_dump_json(exclude_none=True)
        s.put(key("circle", STATE), state)
        time.sleep(1.5)
        assert 4242 not in seqs  # the put never reached the service
        sub.undeclare()
    finally:
        s.close()
        watcher.close()


def test_a_planner_solves_and_streams_but_cannot_swap(certs, port):
    with Client(tls(port), secure=str(certs), role="planner", timeout=10) as planner:
        planner.wait_for("circle")
        assert planner.solve("circle", X0).status in ("ok", "converged")
        got = threading.Event()
        seen: list[int] = []
        with (
            planner.subscribe_plan("circle", lambda p: (seen.append(p.seq), got.set())),
            planner.stream_state("circle") as stream,
        ):
            time.sleep(0.3)
            stream.send(X0, t=0.0, seq=99)
            deadline = time.monotonic() + 10
            while 99 not in seen and time.monotonic() < deadline:
                time.sleep(0.05)
            assert 99 in seen
        with pytest.raises(DeniedError, match="role planner may not query"):
            planner.swap_problem("circle", YAML)
    s = raw(certs, port, "planner")
    try:
        swap = ProblemSwap(yaml=YAML.replace("steps: 20", "steps: 12")).model_dump_json()
        assert not ok_payloads(replies(s, SWAP, swap.encode()))
        info = ProblemInfo.model_validate_json(ok_payloads(replies(s, READ, None))[0])
        assert info.steps == 20  # not swapped
    finally:
        s.close()


def test_an_operator_swaps_and_the_service_serves_throughout(certs, port):
    with Client(tls(port), secure=str(certs), role="operator", timeout=30) as op:
        op.wait_for("circle")
        info = op.swap_problem("circle", YAML.replace("steps: 20", "steps: 12"))
        assert info.steps == 12
        assert len(op.solve("circle", X0).states) == 13
        # a payload on .../problem only reads: a swap has its own key
        with pytest.raises(GraphmpcError, match="only reads") as e:
            op.request("circle", READ, ProblemSwap(yaml=YAML).model_dump_json().encode())
        assert e.value.code == "invalid_request"
        assert op.swap_problem("circle", YAML).steps == 20
        reply = SolveReply.model_validate_json(op.request("circle", SOLVE, SOLVE_BODY))
        assert reply.status in ("ok", "converged")


def test_a_denied_swap_is_logged_at_the_service(certs):
    p = free_port()
    acl_log = {"RUST_LOG": "zenoh::net::routing::interceptor::access_control=trace"}
    proc = Proc(["serve", str(CIRCLE), "--secure", str(certs), "--listen", tls(p)], env=acl_log)
    try:
        proc.wait_line("ready", 90)
        s = raw(certs, p, "viewer")
        try:
            swap = ProblemSwap(yaml=YAML).model_dump_json().encode()
            assert not ok_payloads(replies(s, SWAP, swap))
        finally:
            s.close()
        line = proc.wait_line(
            "is unauthorized to Query (ingress) on graphmpc/@v1/circle/problem/swap", 10
        )
        assert "CertCommonName(viewer)" in line
    finally:
        proc.stop()


def test_the_python_example_of_docs_security_runs_as_written(certs, port, capsys):
    import re

    from tests.system.zenoh_helpers import ROOT

    doc = (ROOT / "docs" / "security.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", doc, flags=re.S)
    code = code.replace("tls/127.0.0.1:7447", tls(port)).replace(
        'secure="certs"', f"secure={str(certs)!r}"
    )
    code = code.replace('open("problems/circle.yaml")', f"open({str(CIRCLE)!r})")
    exec(compile(code, "docs/security.md example", "exec"), {})
    assert "role planner may not query graphmpc/@v1/circle/problem/swap" in capsys.readouterr().out


def test_the_client_table_is_the_acl_the_service_enforces():
    # the client's early DeniedError and the service's ACL come from one table (ROLE_RIGHTS)
    assert allowed("viewer", "ingress", "query", "problem")
    assert allowed("viewer", "ingress", "query", "neighbours")
    assert not allowed("viewer", "ingress", "query", "solve")
    assert allowed("planner", "ingress", "put", "state")
    assert not allowed("planner", "ingress", "query", "problem/swap")
    assert allowed("operator", "ingress", "query", "problem/swap")


# ------------------------------------------------------------------- a vehicle's own instance


def test_a_claimed_instance_keeps_its_warm_start_and_refuses_network_state(tcp_port):
    """Network solves come from a second solver; the owner's sequence is as if alone."""
    ep = endpoint(tcp_port)
    far = {**X0, "p": [-3.0, 4.0, 2.5]}
    with Service([("circle", CIRCLE_PROBLEM, YAML)], listen=[ep]) as svc:
        inst = svc.instances["circle"]
        fly = inst.claim("bridge")
        with Client(ep, timeout=20) as c:
            c.wait_for("circle")
            first = fly(SolveRequest(state=X0, t=0.0))
            for i in range(3):  # a stranger's solves with an unrelated state, in between
                c.solve("circle", far, t=0.05 * i)
            second = fly(SolveRequest(state=X0, t=0.05))
            errors: list[GraphmpcError] = []
            got = threading.Event()

            def on_error(e: GraphmpcError) -> None:
                errors.append(e)
                got.set()

            with (
                c.subscribe_plan("circle", lambda p: None, on_error=on_error),
                c.stream_state("circle") as stream,
            ):
                time.sleep(0.3)
                stream.send(X0, t=0.1)
                assert got.wait(10)
            assert errors[0].code == "owned_by_bridge" and errors[0].path == "state"
    # the same two owner solves on an instance nobody else touched
    alone = Service([("solo", CIRCLE_PROBLEM, YAML)], listen=[]).instances["solo"]
    assert same_solution(first, alone.solve(SolveRequest(state=X0, t=0.0)))
    assert same_solution(second, alone.solve(SolveRequest(state=X0, t=0.05)))


def test_a_secured_router_joins_services_and_enforces_the_roles(certs):
    """router --secure (it enforces the ACL for its clients); a service joins it in client mode."""
    rport = free_port()
    router = Proc(["router", "--secure", str(certs), "--listen", tls(rport)])
    try:
        router.wait_line("ready", 60)
        with serve(
            str(CIRCLE), "--instance", "alpha", "--mode", "client", "--connect", tls(rport),
            "--secure", str(certs), "--log", "warning",
        ):  # fmt: skip
            with Client(tls(rport), secure=str(certs), role="planner", timeout=20) as c:
                c.wait_for("alpha", timeout=30)
                assert c.solve("alpha", X0).status in ("ok", "converged")
            s = raw(certs, rport, "viewer")
            try:
                assert not ok_payloads(
                    list(s.get(key("alpha", SOLVE), payload=SOLVE_BODY, timeout=2))
                )
                assert ok_payloads(list(s.get(key("alpha", READ), timeout=10)))  # a viewer reads
            finally:
                s.close()
    finally:
        router.stop()


# ------------------------------------------------------------------ figures for the docs


def measure(n: int = 300) -> None:  # pragma: no cover - python -m tests.system.test_security
    """Solve round trip over plain TCP and over mutual TLS + ACL (docs/security.md)."""
    import statistics
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        make_certs(d)
        for secure in (None, d):
            p = free_port()
            ep = tls(p) if secure else endpoint(p)
            with Service([("circle", CIRCLE_PROBLEM, YAML)], listen=[ep], secure=secure):
                with Client(ep, secure=secure, role="planner") as c:
                    c.wait_for("circle")
                    for _ in range(20):
                        c.solve("circle", X0)
                    ms = []
                    for _ in range(n):
                        t0 = time.perf_counter()
                        c.solve("circle", X0)
                        ms.append((time.perf_counter() - t0) * 1e3)
            ms.sort()
            print(
                f"{'mutual TLS + ACL' if secure else 'plain TCP'}: n={n} solve round trip "
                f"p50 {statistics.median(ms):.2f} ms, p99 {ms[int(0.99 * n) - 1]:.2f} ms"
            )


if __name__ == "__main__":  # pragma: no cover
    measure()
