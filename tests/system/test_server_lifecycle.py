"""The service's edges: busy policy, atomic swap under load, CLI errors, config, publish, bridge."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
import types

import pytest

from clients import Client
from schemas.keys import key
from schemas.load import load_problem
from schemas.messages import ErrorReply, Plan, SolveRequest, Status
from schemas.session import ConfigError, open_session, zenoh_config
from tests.system.zenoh_helpers import CIRCLE, ROOT, endpoint, free_port, graphmpc_command, serve

pytestmark = pytest.mark.timeout(240)

PROBLEM = load_problem(CIRCLE)
X0 = PROBLEM.initial_state
YAML = CIRCLE.read_text()


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        graphmpc_command() + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_full_queue_answers_busy_and_keeps_serving():
    p = free_port()
    with serve(str(CIRCLE), "--listen", endpoint(p), "--queue", "1", "--log", "warning"):
        session = open_session(zenoh_config(mode="client", connect=[endpoint(p)]))
        try:
            answers: list[str] = []
            lock = threading.Lock()
            done = threading.Event()
            n = 40

            def on_reply(reply) -> None:
                with lock:
                    if reply.ok is not None:
                        answers.append("ok")
                    else:
                        answers.append(
                            ErrorReply.model_validate_json(reply.err.payload.to_bytes()).code
                        )
                    if len(answers) == n:
                        done.set()

            body = json.dumps({"state": X0}).encode()
            for _ in range(n):  # all at once: the callback form of get does not block
                session.get(key("circle", "solve"), on_reply, payload=body, timeout=60)
            assert done.wait(120), answers
            assert set(answers) <= {"ok", "busy"}, answers
            assert "busy" in answers and "ok" in answers
        finally:
            session.close()
        with Client(endpoint(p)) as c:  # still serving
            assert c.solve("circle", X0).status in ("ok", "converged")


@pytest.mark.slow  # test_fuzz_service.py races swaps in make test
def test_swaps_are_atomic_under_load():
    p = free_port()
    short = YAML.replace("horizon: {steps: 20, dt: 0.05}", "horizon: {steps: 10, dt: 0.05}")
    with serve(str(CIRCLE), "--listen", endpoint(p), "--log", "warning"):
        with Client(endpoint(p), timeout=60) as c:
            lengths: list[int] = []
            errors: list[Exception] = []
            stop = threading.Event()

            def solver_loop() -> None:
                with Client(endpoint(p), timeout=60) as c2:
                    while not stop.is_set():
                        try:
                            lengths.append(len(c2.solve("circle", X0).states))
                        except Exception as e:
                            errors.append(e)

            t = threading.Thread(target=solver_loop)
            t.start()
            try:
                for i in range(6):
                    c.swap_problem("circle", short if i % 2 == 0 else YAML)
                    time.sleep(0.1)
            finally:
                stop.set()
                t.join(60)
            assert not errors, errors
            assert set(lengths) <= {11, 21} and lengths  # never a half-swapped graph


def test_several_files_with_prefix(tmp_path):
    other = tmp_path / "small.yaml"
    other.write_text(
        YAML.replace("name: circle", "name: small").replace("radius: 2.0", "radius: 1.0")
    )
    p = free_port()
    with serve(
        str(CIRCLE),
        str(other),
        "--instance-prefix",
        "uav1",
        "--listen",
        endpoint(p),
        ready=("ready uav1-circle", "ready uav1-small"),
    ):
        with Client(endpoint(p)) as c:
            assert c.instances() == ["uav1-circle", "uav1-small"]
            big = c.solve("uav1-circle", X0)
            small = c.solve("uav1-small", X0)
            assert (big.instance, small.instance) == ("uav1-circle", "uav1-small")
            # The references differ: radius 2 vs 1 circle.
            assert big.reference[-1]["p"] != pytest.approx(small.reference[-1]["p"])


def test_cli_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(YAML.replace("alpha: 2.0", "alpha: -1.0"))
    r = run_cli("serve", str(bad), "--listen", endpoint(free_port()))
    assert r.returncode == 2 and "factors[6].alpha" in r.stderr, r.stderr

    r = run_cli("serve", str(CIRCLE), str(CIRCLE), "--instance", "x")
    assert r.returncode != 0 and "--instance-prefix" in r.stderr

    r = run_cli("serve", str(CIRCLE), "--mode", "client")
    assert r.returncode == 2 and "--connect" in r.stderr

    r = run_cli("serve", str(CIRCLE), str(CIRCLE), "--listen", endpoint(free_port()))
    assert r.returncode == 2 and "unique" in r.stderr


def test_sigterm_shuts_down_cleanly():
    p = free_port()
    with serve(str(CIRCLE), "--listen", endpoint(p)) as proc:
        with Client(endpoint(p)) as c:
            c.solve("circle", X0)
        assert proc.stop() == 0
    assert "Traceback" not in "\n".join(proc.stderr), proc.log()


def test_config_file_and_multicast_default(tmp_path):
    def multicast(config) -> bool:
        return json.loads(config.get_json("scouting/multicast/enabled"))

    assert multicast(zenoh_config()) is False
    p = free_port()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(
        "{\n  // JSON5: comments are fine\n"
        f'  listen: {{ endpoints: ["{endpoint(p)}"] }},\n'
        "  scouting: { multicast: { enabled: true } },\n}\n"
    )
    assert multicast(zenoh_config(config_path=cfg)) is True
    cfg.write_text(f'{{ listen: {{ endpoints: ["{endpoint(p)}"] }} }}')
    with serve(str(CIRCLE), "--config", str(cfg)):
        with Client(endpoint(p)) as c:
            assert c.instances() == ["circle"]
    with pytest.raises(ConfigError):
        zenoh_config(config_path=tmp_path / "missing.json5")
    with pytest.raises(ConfigError):
        Client(endpoint(free_port()))  # nothing listens there


def test_in_process_publish_and_bridge_hookup(monkeypatch):
    """instance.publish reaches a subscriber; --mavsdk calls start_bridge with solve/publish."""
    from service.commands import serve as serve_cmd
    from service.server import Service

    p = free_port()
    with Service([("local", PROBLEM, YAML)], listen=[endpoint(p)]) as svc:
        got, done = [], threading.Event()
        with Client(endpoint(p)) as c:
            sub = c.session.declare_subscriber(
                key("local", "status"), lambda s: (got.append(s.payload.to_bytes()), done.set())
            )
            time.sleep(0.3)
            status = Status(instance="local", t=1.0, state="streaming")
            svc.instances["local"].publish("status", status)
            assert done.wait(10)
            assert Status.model_validate_json(got[0]) == status
            sub.undeclare()

            # A plan the bridge publishes carries the catalogue of the solver that computed it.
            plans, seen = [], threading.Event()
            sub = c.session.declare_subscriber(
                key("local", "plan"), lambda s: (plans.append(s.payload.to_bytes()), seen.set())
            )
            time.sleep(0.3)
            inst = svc.instances["local"]
            reply = inst.solve(SolveRequest(state=X0))
            flown = Plan.model_validate(reply.model_dump() | {"seq": 3})
            cid = c.get_problem("local").catalogue_id
            assert cid and flown.catalogue_id == cid
            inst.publish("plan", flown)
            assert seen.wait(10)
            assert Plan.model_validate_json(plans[-1]).catalogue_id == cid
            sub.undeclare()

        calls = {}

        class Handle:
            def stop(self):
                calls["stopped"] = True

        def start_bridge(solve, problem, instance, url, **kw):
            calls.update(instance=instance, url=url, problem=problem, **kw)
            calls["reply"] = solve(__import__("schemas.messages").messages.SolveRequest(state=X0))
            return Handle()

        fake = types.ModuleType("service.bridge")
        fake.start_bridge = start_bridge
        monkeypatch.setitem(sys.modules, "service.bridge", fake)
        args = argparse.Namespace(
            mavsdk="udpin://127.0.0.1:14540",
            offboard=True,
            rate=25.0,
            failsafe="hold",
            telemetry_timeout=0.5,
            max_failures=4,
            plan_max_age=0.3,
            divergence=2.0,
        )
        handle = serve_cmd._start_bridge(svc, "local", args)
        assert calls["instance"] == "local" and calls["url"] == "udpin://127.0.0.1:14540"
        assert (calls["offboard"], calls["rate_hz"], calls["failsafe"]) == (True, 25.0, "hold")
        assert (calls["telemetry_timeout_s"], calls["max_failures"]) == (0.5, 4)
        assert calls["reply"].status in ("ok", "converged")
        assert calls["publish"] == svc.instances["local"].publish
        handle.stop()
        assert calls["stopped"]
