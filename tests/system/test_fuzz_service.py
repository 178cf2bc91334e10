"""Random and mutated wire messages and problem files to a live service; it must answer each
query, never with `internal`, and stay correct.

CI runs a slice (GRAPHMPC_FUZZ_MESSAGES=1000 wire messages, GRAPHMPC_FUZZ_PROBLEMS=20 problem
files by default); `make fuzz` runs the issue's 10,000 and 2,000 (docs/reliability.md). The
examples come from hypothesis with a fixed seed (derandomize), so a run is reproducible.

Determinism: the solver warm-starts from its previous solve, so after the fuzz the same request
would not give the same answer as before it (and an accepted mutated obstacle update or problem
swap changes the problem itself). Instead of bending the service, the test uses what the
protocol already offers: swapping in the original YAML compiles a fresh solver, and a fresh
solver's first answer is deterministic. So: reset, solve, fuzz, reset, solve, and the two
answers (and an in-process fresh Solver's) must agree to 1e-9.

Issue 23 adds swaps racing a state stream and queries (every plan and reply must name the
problem that computed it; GRAPHMPC_FUZZ_SWAPS, 4 by default, 16 in `make fuzz`) and a damaged,
foreign, planted or world-writable kernel cache under a live service.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clients import Client
from schemas import keys
from schemas.keys import ERROR, JSON, SWAP, key
from schemas.load import load_problem
from schemas.messages import ErrorReply, ProblemInfo, SolveReply
from service.manifolds import manifold
from tests.system.zenoh_helpers import CIRCLE, PROBLEMS, endpoint, free_port, same_solution, serve

N_MESSAGES = int(os.environ.get("GRAPHMPC_FUZZ_MESSAGES", "1000"))
N_PROBLEMS = int(os.environ.get("GRAPHMPC_FUZZ_PROBLEMS", "20"))
pytestmark = pytest.mark.timeout(120 + 0.1 * N_MESSAGES + 3 * N_PROBLEMS)

PROBLEM = load_problem(CIRCLE)
X0 = PROBLEM.initial_state
YAML = CIRCLE.read_text()
# the shipped problems: the seeds the problem-file mutations start from
SEEDS = {p.name: p.read_text() for p in sorted(Path(PROBLEMS).glob("*.yaml"))}
# codes a bad message may get; `internal` (a bug) and `busy` (one client, in sequence) may not
ALLOWED = {"internal", "busy"}

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**20), 10**20)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
numbers = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(10**6), 10**6)
COMPONENTS = ["R", "p", "v", "q", ""]
TOP_KEYS = ["state", "t", "obstacles", "reference", "seq", "extra"]
# JSON text that Python's json reads but no valid message holds (issue 11, items 2, 3 and 6)
HOSTILE_JSON = [
    "NaN",
    "Infinity",
    "-Infinity",
    "1e999",
    "1e308",
    '"0.5"',
    "true",
    "null",
    "1" * 4400,
    "-" + "9" * 400,
    '"\\ud800"',
    '{"\\udfff": [1]}',
    '["2", "0", "1"]',
    "[true, 0, 1]",
    "[" * 3000 + "]" * 3000,
    '{"a": ' * 500 + "1" + "}" * 500,
]


@st.composite
def mutated_request(draw) -> bytes:
    req: dict = {"state": {k: list(v) for k, v in X0.items()}, "t": 0.0}
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.integers(0, 6))
        if op == 0:
            req[draw(st.sampled_from(TOP_KEYS))] = draw(json_values)
        elif op == 1:
            req.pop(draw(st.sampled_from(TOP_KEYS)), None)
        elif op == 2 and isinstance(req.get("state"), dict):
            req["state"][draw(st.sampled_from(COMPONENTS))] = draw(
                st.lists(numbers, max_size=8) | json_values
            )
        elif op == 3 and isinstance(req.get("state"), dict):
            req["state"].pop(draw(st.sampled_from(COMPONENTS)), None)
        elif op == 4 and isinstance(req.get("state"), dict):
            comp = req["state"].get(draw(st.sampled_from(["R", "p", "v"])))
            if isinstance(comp, list) and comp:
                comp[draw(st.integers(0, len(comp) - 1))] = draw(numbers | json_values)
        elif op == 5:
            req["obstacles"] = [
                {
                    "name": draw(st.sampled_from(["ball", "nope", ""])),
                    "position": draw(st.lists(numbers, min_size=2, max_size=4)),
                    "velocity": draw(st.lists(numbers, min_size=3, max_size=3)),
                    **({"radius": draw(numbers)} if draw(st.booleans()) else {}),
                }
            ]
        else:
            req["t"] = draw(numbers)
    return _text_mutation(draw, json.dumps(req))


def _text_mutation(draw, text: str) -> bytes:
    op = draw(st.integers(0, 6))
    if op == 0:  # a number becomes something JSON does not have (or a string)
        lit = draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", '"x"', "null"]))
        return re.sub(r"-?\d+\.\d+", lit, text, count=1).encode()
    if op == 1:  # truncated
        return text[: draw(st.integers(0, len(text)))].encode()
    if op == 2:  # a stray byte
        i = draw(st.integers(0, len(text)))
        return text[:i].encode() + draw(st.binary(min_size=1, max_size=3)) + text[i:].encode()
    if op == 3:  # a hostile JSON value in place of a number, or of a key
        lit = draw(st.sampled_from(HOSTILE_JSON))
        if draw(st.booleans()):
            return re.sub(r"-?\d+(\.\d+)?", lambda _: lit, text, count=1).encode()
        return re.sub(r'"(R|p|v|t|name|state)"', r'"\\ud800"', text, count=1).encode()
    return text.encode()  # often still valid: the service must solve it and stay sane


@st.composite
def mutated_obstacles(draw) -> bytes:
    body = {
        "obstacles": [
            {
                "name": draw(st.sampled_from(["ball", "nope"])),
                "position": draw(st.lists(numbers, max_size=4)),
            }
        ]
    }
    if draw(st.booleans()):
        body = draw(json_values)
    return _text_mutation(draw, json.dumps(body))


# ----------------------------------------------------------------------- problem files

# YAML text that safe_load reads but no valid problem holds (issue 11, items 3 and 5)
HOSTILE_YAML = [
    ".inf",
    "-.inf",
    ".nan",
    "1e300",
    "1e308",
    "-1",
    "0",
    "1" * 4400,
    '"1.0"',
    "true",
    "null",
    "[]",
    "{}",
    "[.nan, .nan]",
    "[1, 2, 3, 4, 5, 6, 7]",
    "x" * 100,
    "!!binary aGVsbG8=",
    "!!python/object:os.system x",
    "2001-12-14",
    "*nowhere",
    "[" * 1000 + "]" * 1000,
    "'\\ud800'",
    '"\\ud800"',
    '\'1 + __import__("os").system("true")\'',
]


def _paths(node, here=()) -> list[tuple]:
    out = [here]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*here, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*here, i))
    return out


def _parent(data, path):
    for p in path[:-1]:
        data = data[p]
    return data


@st.composite
def mutated_problem(draw, seeds: tuple[str, ...] = tuple(sorted(SEEDS))) -> str:
    """A shipped problem with 1-3 structural edits (a hostile value, a deleted or renamed key,
    a duplicated list item), then maybe a text edit; or a seed unchanged (a valid swap)."""
    seed = draw(st.sampled_from(seeds))
    if draw(st.integers(0, 19)) == 19:  # not 0: hypothesis draws its minimum often
        return SEEDS[seed]
    data = yaml.safe_load(SEEDS[seed])
    hostile: list[str] = []
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(data) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, last = _parent(data, path), path[-1]
        op = draw(st.integers(0, 4))
        if op <= 1:  # a hostile value (a placeholder now: some cannot be dumped as YAML)
            hostile.append(draw(st.sampled_from(HOSTILE_YAML)))
            parent[last] = f"__HOSTILE_{len(hostile) - 1}__"
        elif op == 2:
            parent[last] = draw(json_values)
        elif op == 3:
            del parent[last]
        elif isinstance(parent, list):
            parent.append(parent[last])
        else:
            parent[draw(st.sampled_from(["bogus", "type", "name", "sigma", "radius"]))] = (
                parent.pop(last)
            )
    text = yaml.safe_dump(data, sort_keys=False)
    for i, h in enumerate(hostile):
        text = text.replace(f"'__HOSTILE_{i}__'", h).replace(f"__HOSTILE_{i}__", h)
    op = draw(st.integers(0, 5))
    if op == 0:
        text = text[: draw(st.integers(0, len(text)))]
    elif op == 1:
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.text(min_size=1, max_size=4)) + text[i:]
    return text


random_problem = st.one_of(
    json_values.map(lambda v: yaml.safe_dump(v)),
    st.text(max_size=200),
    st.dictionaries(
        st.sampled_from(["name", "model", "state", "controls", "horizon", "factors"]),
        json_values,
        max_size=6,
    ).map(yaml.safe_dump),
)


def _swap_payload(draw_text: str, draw) -> bytes:
    op = draw(st.integers(0, 9))
    if op == 0:
        return draw(st.binary(max_size=60))
    if op == 1:
        return json.dumps({"yaml": draw_text, "extra": 1}).encode()
    return json.dumps({"yaml": draw_text}).encode()


@st.composite
def problem_message(draw, seeds: tuple[str, ...] = tuple(sorted(SEEDS))) -> bytes:
    text = draw(mutated_problem(seeds)) if draw(st.integers(0, 4)) else draw(random_problem)
    return _swap_payload(text, draw)


# ------------------------------------------------------------------------------- the mix


def _wire(i: int):
    """(suffix, payload) by percentile: mostly solves, some puts, 2 % problem swaps (of circle:
    an accepted one is swapped back, so the solves that follow stay meaningful)."""
    if i < 2:
        return st.tuples(st.just("swap"), problem_message(("circle.yaml",)))
    if i < 6:
        return st.tuples(st.just("problem"), st.binary(max_size=40))
    if i < 16:
        return st.tuples(st.just("solve"), st.binary(max_size=120))
    if i < 26:
        return st.tuples(st.just("solve"), json_values.map(lambda v: json.dumps(v).encode()))
    if i < 76:
        return st.tuples(st.just("solve"), mutated_request())
    if i < 88:
        return st.tuples(st.just("state"), mutated_request() | st.binary(max_size=60))
    return st.tuples(st.just("obstacles"), mutated_obstacles())


wire_messages = st.integers(0, 99).flatmap(_wire)
problem_messages = st.tuples(st.just("swap"), problem_message())


class Fuzzer:
    """Sends one message and checks what came back; counts everything."""

    def __init__(self, client: Client, swap_suffix: str):
        self.client, self.swap_suffix = client, swap_suffix
        self.restore = True  # after an accepted swap, swap circle back in
        self.counts: Counter[str] = Counter()
        self.codes: Counter[str] = Counter()
        self.put_errors: list[ErrorReply] = []
        self._lock = threading.Lock()

    def on_error(self, sample) -> None:  # the service's answer to a bad put
        err = ErrorReply.model_validate_json(sample.payload.to_bytes())
        with self._lock:
            self.put_errors.append(err)

    def send(self, message: tuple[str, bytes]) -> None:
        suffix, payload = message
        self.counts["sent"] += 1
        if suffix in ("state", "obstacles"):
            self.counts["puts"] += 1
            self.client.session.put(key("circle", suffix), payload, encoding=JSON)
            return
        k = key("circle", self.swap_suffix if suffix == "swap" else suffix)
        t0 = time.monotonic()
        replies = list(self.client.session.get(k, payload=payload, encoding=JSON, timeout=60))
        self.counts["queries"] += 1
        assert len(replies) == 1, ("unanswered" if not replies else "replies", payload[:300])
        r = replies[0]
        if r.ok is not None:
            self.counts["ok"] += 1
            model = SolveReply if suffix == "solve" else ProblemInfo
            model.model_validate_json(r.ok.payload.to_bytes())
            if suffix == "swap":
                self.counts["swaps_accepted"] += 1
                if self.restore:
                    self.client.swap_problem("circle", YAML)
        else:
            self.counts["err"] += 1
            err = ErrorReply.model_validate_json(r.err.payload.to_bytes())
            self.codes[err.code] += 1
            assert err.code not in ALLOWED, (payload[:300], err)
        self.counts["max_reply_ms"] = max(
            self.counts["max_reply_ms"], round(1000 * (time.monotonic() - t0))
        )


def _swap_suffix(client: Client) -> str:
    """`problem/swap` (issue 11); `problem` on a service from before the key moved."""
    body = json.dumps({"yaml": YAML}).encode()
    replies = list(client.session.get(key("circle", SWAP), payload=body, encoding=JSON, timeout=5))
    return SWAP if replies and replies[0].ok is not None else keys.PROBLEM


def _run(strategy, count: int, fuzzer: Fuzzer) -> None:
    @settings(
        max_examples=count,
        deadline=None,
        database=None,
        derandomize=True,  # the fixed seed: the same messages every run
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def one(message: tuple[str, bytes]) -> None:
        fuzzer.send(message)

    one()


def test_fuzz_then_same_answer():
    from service.solver import Solver

    port = free_port()
    with serve(str(CIRCLE), "--listen", endpoint(port), "--log", "warning") as proc:
        with Client(endpoint(port), timeout=60) as client:
            client.wait_for("circle")
            fuzzer = Fuzzer(client, _swap_suffix(client))
            client.swap_problem("circle", YAML)
            before = client.solve("circle", X0, t=0.0)
            assert same_solution(before, Solver(PROBLEM).solve(X0, 0.0))
            sub = client.session.declare_subscriber(key("circle", ERROR), fuzzer.on_error)
            t0 = time.monotonic()
            try:
                _run(wire_messages, N_MESSAGES, fuzzer)
                wire = dict(fuzzer.counts)
                fuzzer.restore = False  # any shipped problem may stay in force: solves stop
                _run(problem_messages, N_PROBLEMS, fuzzer)
                time.sleep(1.0)  # the last puts' error publications
            finally:
                sub.undeclare()
            elapsed = time.monotonic() - t0
            counts = fuzzer.counts
            print(
                f"\nfuzz: {N_MESSAGES} wire messages + {N_PROBLEMS} problem files in "
                f"{elapsed:.0f} s: {dict(counts)}; error codes {dict(fuzzer.codes)}; "
                f"{len(fuzzer.put_errors)} put errors published; wire part {wire}"
            )
            assert counts["sent"] >= N_MESSAGES + N_PROBLEMS, counts
            assert counts["err"] > 100 and counts["ok"] > 10, counts  # both paths exercised
            assert {"invalid_json", "invalid_request", "non_finite"} <= set(fuzzer.codes)
            if N_PROBLEMS:
                assert fuzzer.codes["invalid_problem"] > N_PROBLEMS // 2, fuzzer.codes
            assert fuzzer.put_errors, "no bad put was answered on the error key"
            assert not {e.code for e in fuzzer.put_errors} & ALLOWED, fuzzer.put_errors[:5]

            client.swap_problem("circle", YAML)  # fresh solver: no warm start, no estimates
            after = client.solve("circle", X0, t=0.0)
            assert same_solution(before, after), (before.cost, after.cost)
        assert proc.popen.poll() is None, proc.log()  # still up
        assert not any("Traceback" in line for line in proc.stderr), proc.log()


# ------------------------------------------------------------------- swaps racing solves

N_SWAPS = int(os.environ.get("GRAPHMPC_FUZZ_SWAPS", "4"))
BALL2 = "  - {name: ball2, shape: sphere, center: [-2.0, 0.0, 1.0], radius: 0.3}\n"
TWO_BALLS = YAML.replace("initial_state:", BALL2 + "initial_state:", 1)


def test_swaps_racing_a_state_stream_and_queries_mislabel_no_plan():
    """Issue 23, D1: while circle and circle-plus-ball2 are swapped back and forth, a 100 Hz
    state stream and back-to-back solve queries run; every plan and reply must name the problem
    that computed it: its residual names are that problem's factors."""
    assert TWO_BALLS != YAML
    port = free_port()
    with serve(str(CIRCLE), "--listen", endpoint(port), "--log", "warning") as proc:
        with Client(endpoint(port), timeout=60) as client:
            client.wait_for("circle")
            factors = {}  # catalogue_id -> the factor names of that problem
            info = client.get_problem("circle")
            factors[info.catalogue_id] = set(info.factors)
            answers: list[tuple[str, str, set[str], str]] = []  # (what, id, names, status)
            lock, stop = threading.Lock(), threading.Event()

            def keep(what: str, reply) -> None:
                with lock:
                    answers.append((what, reply.catalogue_id, set(reply.residuals), reply.status))

            def stream() -> None:
                with client.stream_state("circle") as states:
                    seq = 0
                    while not stop.is_set():
                        seq += 1
                        states.send(X0, t=0.01 * seq, seq=seq)
                        time.sleep(0.01)

            def query() -> None:
                while not stop.is_set():
                    try:
                        keep("reply", client.solve("circle", X0, t=0.0))
                    except Exception as e:  # noqa: BLE001 - counted: none is expected
                        with lock:
                            answers.append(("error", str(e), set(), ""))

            with client.subscribe_plan("circle", lambda plan: keep("plan", plan)):
                threads = [threading.Thread(target=f, daemon=True) for f in (stream, query)]
                for th in threads:
                    th.start()
                try:
                    for i in range(N_SWAPS):
                        info = client.swap_problem("circle", TWO_BALLS if i % 2 == 0 else YAML)
                        factors[info.catalogue_id] = set(info.factors)
                        time.sleep(0.3)
                finally:
                    stop.set()
                    for th in threads:
                        th.join(10)
                time.sleep(1.0)  # the last plans
        assert len(factors) == 2 and proc.popen.poll() is None, proc.log()
    errors = [a for a in answers if a[0] == "error"]
    assert not errors, errors[:3]
    bad = [
        (what, cid, sorted(names ^ factors.get(cid, set()))[:3], status)
        for what, cid, names, status in answers
        if cid not in factors
        or (status != "diverged" and names != factors[cid])
        or not names <= factors[cid]
    ]
    plans = sum(1 for a in answers if a[0] == "plan")
    print(f"\nswap race: {N_SWAPS} swaps, {plans} plans, {len(answers) - plans} replies checked")
    assert plans > 200 and len(answers) - plans > 20, (plans, len(answers))
    assert not bad, (len(bad), bad[:3])


# ------------------------------------------------------------------------ the kernel cache


# The kernel-cache attacks need kernels to damage, not a large one: the rover's compiles in a
# fifth of circle's time, and the service treats every cached library alike.
ROVER_FILE = Path(PROBLEMS) / "rover.yaml"
ROVER = ROVER_FILE.read_text()
ROVER_X0 = load_problem(ROVER_FILE).initial_state
ROVER_3 = ROVER.replace(
    "initial_state:",
    "  - {name: cone, shape: cylinder, center: [1.0, 3.0], radius: 0.2}\ninitial_state:",
    1,
)


def _kernel_path(text: str):
    """Where the service's kernel of this problem lives in the cache ($GRAPHMPC_CACHE_DIR)."""
    from schemas.load import parse_problem
    from service.compiler.program import Program

    return Program(parse_problem(text)).library.path


def _replace(path: Path, data: bytes) -> None:
    path.unlink()  # a new file: this process may have the old one mapped
    path.write_bytes(data)


def _plant(path: Path, marker: Path) -> None:
    """A library whose constructor writes `marker` when loaded, under `path`."""
    src = path.with_name("evil.c")
    src.write_text(
        "#include <stdio.h>\n__attribute__((constructor)) static void run(void) {\n"
        f'  FILE *f = fopen("{marker}", "w"); if (f) {{ fputs("ran", f); fclose(f); }}\n}}\n'
    )
    path.unlink()
    import subprocess

    from service.compiler.kernels import find_compiler

    subprocess.run([*find_compiler(), "-shared", "-fPIC", "-o", str(path), str(src)], check=True)
    src.unlink()


def test_a_damaged_or_planted_kernel_cache_never_crashes_or_runs_foreign_code(
    tmp_path, monkeypatch
):
    """Issue 23, D2-D4 against a live service: the rover's cached kernel truncated to 1,000 bytes
    (it was SIGBUS at start), the swapped-in problem's replaced by another problem's valid kernel
    and its digest (AttributeError, exit 1), and another's by a library with a constructor (it
    ran inside the service). Each is rebuilt with one log line; every answer is a good one."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("GRAPHMPC_CACHE_DIR", str(cache))
    steps12 = ROVER.replace("steps: 20", "steps: 12")
    assert steps12 != ROVER
    rover, two, twelve = (_kernel_path(t) for t in (ROVER, ROVER_3, steps12))
    assert len({rover, two, twelve}) == 3
    _replace(rover, rover.read_bytes()[:1000])
    _replace(two, twelve.read_bytes())
    (two.parent / f"{two.name}.sha256").write_text(
        (twelve.parent / f"{twelve.name}.sha256").read_text()
    )
    marker = tmp_path / "ran"
    _plant(twelve, marker)
    port = free_port()
    with serve(str(ROVER_FILE), "--listen", endpoint(port)) as proc:
        with Client(endpoint(port), timeout=60) as client:
            client.wait_for("rover")
            assert client.solve("rover", ROVER_X0).status in ("ok", "converged")
            for text in (ROVER_3, steps12, ROVER):
                info = client.swap_problem("rover", text)
                reply = client.solve("rover", ROVER_X0)
                assert reply.catalogue_id == info.catalogue_id
                assert set(reply.residuals) == set(info.factors)
            # D5: the swapped-out problems' kernels are unloaded (was one more per swap)
            maps = Path(f"/proc/{proc.popen.pid}/maps")
            if maps.exists():
                mapped = {line.split()[-1] for line in maps.read_text().splitlines()}
                # besides the groups' numeric paths (one library per group and process, the
                # same C whatever the problem: service/manifolds/generated.py)
                groups = {manifold(n).paths.build().path.name for n in ("SE2", "SO3")}
                here = {Path(m).name for m in mapped if m.startswith(str(cache))}
                assert here - groups == {rover.name}, here
        assert proc.popen.poll() is None, proc.log()
    assert not marker.exists(), "a planted library's constructor ran in the service"
    log = proc.log()
    assert "Traceback" not in log, log
    stale = [line for line in proc.stderr if "is stale" in line]
    assert any(rover.name in line for line in stale), log  # the swaps' are the child's
    assert all(_verified(p) for p in (rover, two, twelve))


def _verified(path: Path) -> bool:
    import hashlib

    tag, key, digest, size = path.with_name(path.name + ".sha256").read_text().split()
    data = path.read_bytes()
    return len(data) == int(size) and hashlib.sha256(data).hexdigest() == digest


def test_a_cache_directory_others_can_write_is_not_used(tmp_path, monkeypatch):
    """Issue 23, D4: a world-writable cache directory was accepted without a word. Now nothing
    in it is loaded (a planted library there never runs) and the service says so once."""
    cache = tmp_path / "shared"
    monkeypatch.setenv("GRAPHMPC_CACHE_DIR", str(cache))
    rover = _kernel_path(ROVER)
    marker = tmp_path / "ran"
    _plant(rover, marker)
    cache.chmod(0o777)
    port = free_port()
    with serve(str(ROVER_FILE), "--listen", endpoint(port)) as proc:
        with Client(endpoint(port), timeout=60) as client:
            client.wait_for("rover")
            assert client.solve("rover", ROVER_X0).status in ("ok", "converged")
            info = client.swap_problem("rover", ROVER_3)
            assert client.solve("rover", ROVER_X0).catalogue_id == info.catalogue_id
        assert proc.popen.poll() is None, proc.log()
    assert not marker.exists(), "a library in a world-writable cache ran in the service"
    refused = [line for line in proc.stderr if "refused" in line and str(cache) in line]
    assert len(refused) == 1 and "writable by group or others" in refused[0], proc.log()
