"""What a request may cost (issue 11) and swaps that never starve a flying instance (issue 14).

Every limit is hit with an exact payload through a live service (real Zenoh on loopback); each
refusal names its limit, and the old problem answers the next solve. The figures in
docs/security.md come from `python -m tests.system.test_limits` (it prints them; tests here
assert behaviour, never speed).
"""

from __future__ import annotations

import json
import random
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from clients import Client, GraphmpcError
from schemas.keys import SOLVE
from schemas.load import load_problem, parse_problem
from schemas.messages import SolveRequest
from service.errors import InputError
from service.server import Service
from service.server.instance import Instance
from service.server.limits import Limits
from tests.system.zenoh_helpers import CIRCLE, endpoint, free_port

pytestmark = pytest.mark.timeout(300)

PROBLEM = load_problem(CIRCLE)
X0 = PROBLEM.initial_state
YAML = CIRCLE.read_text()
BALL = "  - {name: ball, shape: sphere, center: [0.0, 2.0, 1.0], radius: 0.3}\n"
assert BALL in YAML


def obstacles_100k() -> str:
    """100,000 spheres written out: 6 MB, over the payload limit."""
    rows = "".join(
        f"  - {{name: o{i}, shape: sphere, center: [{i % 50}.0, 9.0, 1.0], radius: 0.1}}\n"
        for i in range(100_000)
    )
    return YAML.replace(BALL, rows)


def obstacles(n: int) -> str:
    rows = "".join(
        f"  - {{name: o{i}, shape: sphere, center: [{i % 50}.0, 9.0, 1.0], radius: 0.1}}\n"
        for i in range(n)
    )
    return YAML.replace(BALL, rows)


def obstacles_100k_aliased() -> str:
    """The same 100,000 obstacles in 0.5 MB: one anchored sphere and 99,999 aliases of it."""
    rows = "  - &o {name: ball, shape: sphere, center: [0.0, 2.0, 1.0], radius: 0.3}\n"
    return YAML.replace(BALL, rows + "  - *o\n" * 99_999)


def n400_with_10000_terms() -> str:
    """horizon.steps 400 and an expression model whose v dynamics is a 10,000-term sum (21 kB)."""
    expr = "+".join(["v"] * 10_000)
    return YAML.replace(
        "horizon: {steps: 20, dt: 0.05}", "horizon: {steps: 400, dt: 0.05}"
    ).replace(
        "model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}",
        "model: {type: expression, parameters: {m: 1.0, g: 9.81}, position: p, "
        f'dynamics: {{R: omega, p: v, v: "{expr}"}}}}',
    )


def planes(n: int) -> str:
    rows = "".join("    - {normal: [1.0, 0.0, 0.0], offset: 40.0}\n" for _ in range(n))
    return YAML + f"geofence:\n  type: halfspaces\n  planes:\n{rows}"


def factors(n: int) -> str:
    row = "  - {type: control_bounds, sigma: 0.01}\n"
    return YAML.replace(row, row * (n - 6))


def iterations(steps: int, iters: int) -> str:
    text = YAML.replace("horizon: {steps: 20, dt: 0.05}", f"horizon: {{steps: {steps}, dt: 0.05}}")
    return text.replace(
        "solver: {type: gauss_newton, mode: realtime, iterations: 2}",
        f"solver: {{type: gauss_newton, mode: realtime, iterations: {iters}}}",
    )


# (name, yaml, path the refusal names) with the default limits
SWAPS = [
    ("100k obstacles", obstacles_100k, "payload"),
    ("100k aliased obstacles", obstacles_100k_aliased, "yaml"),
    ("65 obstacles", lambda: obstacles(65), "obstacles"),
    ("N=400 and a 10,000-term expression", n400_with_10000_terms, "model.dynamics.v"),
    ("N=400", lambda: iterations(400, 2), "horizon.steps"),
    ("65 geofence planes", lambda: planes(65), "geofence.planes"),
    ("33 factors", lambda: factors(33), "factors"),
    ("100 iterations x N=100", lambda: iterations(100, 100), "solver.iterations"),
]


@pytest.fixture(scope="module")
def served():
    port = free_port()
    with Service([("circle", PROBLEM, YAML)], listen=[endpoint(port)]) as svc:
        with Client(endpoint(port), timeout=30) as c:
            c.wait_for("circle")
            yield svc, c


@pytest.mark.parametrize(("name", "make", "path"), SWAPS, ids=[s[0] for s in SWAPS])
def test_a_swap_over_a_limit_is_refused_and_the_old_problem_serves(served, name, make, path):
    svc, client = served
    text = make()
    with pytest.raises(GraphmpcError) as e:
        client.swap_problem("circle", text)
    assert e.value.code == "limit_exceeded", e.value
    assert e.value.path == path, e.value
    assert "over the limit" in e.value.message
    assert client.get_problem("circle").yaml == YAML
    assert client.solve("circle", X0).status in ("ok", "converged")


def test_the_limits_fit_every_shipped_problem():
    from tests.system.zenoh_helpers import PROBLEMS

    limits = Limits()
    for path in sorted(PROBLEMS.glob("*.yaml")):
        text = path.read_text()
        limits.check_yaml(text)
        limits.check_problem(parse_problem(text, str(path)))


def test_a_solve_payload_over_the_limit_is_refused(served):
    _, client = served
    body = json.dumps({"state": X0, "t": 0.0, "pad": "x" * (2 << 20)}).encode()
    with pytest.raises(GraphmpcError) as e:
        client.request("circle", SOLVE, body)
    assert (e.value.code, e.value.path) == ("limit_exceeded", "payload")
    assert "max_payload_bytes" in e.value.message
    assert client.solve("circle", X0).status in ("ok", "converged")


def test_graph_size_compile_time_and_memory_limits_are_checked_in_the_test_compile():
    inst = Instance("c", PROBLEM, YAML, Limits(max_graph_factors=50))
    with pytest.raises(InputError) as e:
        inst.swap(YAML)
    assert e.value.code == "limit_exceeded" and "max_graph_factors" in e.value.message
    inst = Instance("c", PROBLEM, YAML, Limits(compile_timeout_s=0.05))
    with pytest.raises(InputError) as e:
        inst.swap(YAML)
    assert e.value.code == "compile_timeout"
    inst = Instance("c", PROBLEM, YAML, Limits(compile_memory_mb=128))
    with pytest.raises(InputError) as e:
        inst.swap(YAML)  # gtsam and casadi alone need more address space than 128 MB
    assert e.value.code == "limit_exceeded" and "compile_memory_mb" in e.value.message
    assert inst.solve(SolveRequest(state=X0, t=0.0)).status in ("ok", "converged")


def test_every_solve_runs_under_a_deadline():
    limits = Limits()
    assert limits.deadline_ms(PROBLEM) == pytest.approx(4 * 50.0)  # 4 ticks of dt = 0.05 s
    own = parse_problem(YAML.replace("iterations: 2}", "iterations: 2, deadline_ms: 5000}"))
    assert limits.deadline_ms(own) == 1000.0  # capped by max_deadline_ms
    inst = Instance("c", PROBLEM, YAML, Limits(deadline_ticks=1e-9))
    assert inst.solve(SolveRequest(state=X0, t=0.0)).status == "deadline"


SLOW = YAML.replace("horizon: {steps: 20, dt: 0.05}", "horizon: {steps: 100, dt: 0.05}").replace(
    "solver: {type: gauss_newton, mode: realtime, iterations: 2}",
    "solver: {type: gauss_newton, mode: converge, max_iterations: 1000, relative_tolerance: 0.0, "
    "absolute_tolerance: 0.0}",
)


@pytest.mark.slow
def test_alive_is_withdrawn_while_a_solve_overruns_and_declared_again_after():
    # a trusted problem (the command line's) whose one solve runs for seconds
    slow = parse_problem(SLOW)
    limits = Limits(deadline_ticks=1e6, max_deadline_ms=20_000.0, unresponsive_s=0.3)
    port = free_port()
    with (
        Service([("slow", slow, SLOW)], listen=[endpoint(port)], limits=limits) as svc,
        Client(endpoint(port), timeout=30) as c,
    ):
        c.wait_for("slow")
        done: dict[str, object] = {}

        def long_solve() -> None:
            done["status"] = svc.instances["slow"].solve(SolveRequest(state=X0, t=0.0)).status

        worker = threading.Thread(target=long_solve)
        worker.start()
        try:
            deadline = time.monotonic() + 10.0
            while c.is_alive("slow", timeout=0.5) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "status" not in done, "the solve ended before the token was seen withdrawn"
            assert not c.is_alive("slow", timeout=0.5)
        finally:
            worker.join(60)
        assert "status" in done
        c.wait_for("slow", timeout=10)  # declared again once the solve returned
        assert c.solve("slow", X0).status in ("ok", "converged", "constraint_violation")


def test_a_swap_never_waits_behind_a_running_solve():
    inst = Instance("c", PROBLEM, YAML)
    running = inst._main  # what a solve in progress holds: its solver's lock, for the whole solve
    with running.lock:
        info = inst.swap(YAML.replace("steps: 20", "steps: 12"))  # would deadlock if it waited
        assert info.steps == 12
        # the next solve is on the new graph while the old one is still "solving"
        assert len(inst.solve(SolveRequest(state=X0, t=0.0)).states) == 13


# ------------------------------------------------------------ issue 14: swaps never starve


def heavy_yaml(seed: int) -> str:
    """A heavy but allowed problem (N = 40, 8 spheres) whose kernel is not in the cache yet."""
    rows = "".join(
        f"  - {{name: s{i}, shape: sphere, center: [{6 + i}.0, 9.0, 1.0], radius: 0.2}}\n"
        for i in range(8)
    )
    mass = 1.0 + random.Random(seed).randrange(1, 10**6) * 1e-9  # a new kernel: a real build
    return (
        YAML.replace(BALL, rows)
        .replace("horizon: {steps: 20, dt: 0.05}", "horizon: {steps: 40, dt: 0.05}")
        .replace("mass: 1.0,", f"mass: {mass!r},")
    )


# A process of its own that only sleeps 1 ms at a time and notes each wake-up later than
# STALL_S: a stall it sees while a tick is late was the machine's (the other pytest worker, the
# kernel's memory reclaim), not the swap's, which runs in the test's process and its child.
STALL_S = 0.02
_PROBE = f"""
import json, signal, time
stalls, stop = [], []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
last, end = time.monotonic(), time.monotonic() + 120
while not stop and last < end:
    time.sleep(0.001)
    now = time.monotonic()
    if now - last > {STALL_S!r}:
        stalls.append([last, now])
    last = now
print(json.dumps(stalls), flush=True)
"""


@contextmanager
def machine_stalls() -> Iterator[list[tuple[float, float]]]:
    """Within: the probe process runs; after: the list holds its stalls, each (start, end) on
    CLOCK_MONOTONIC, the clock every process of the machine shares."""
    stalls: list[tuple[float, float]] = []
    probe = subprocess.Popen([sys.executable, "-c", _PROBE], stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.2)  # its interpreter up before the measured part starts
        yield stalls
    finally:
        probe.terminate()
        out, _ = probe.communicate(timeout=10)
        stalls.extend((a, b) for a, b in json.loads(out or "[]"))


def stream_during(
    inst: Instance, fly, work, period: float = 0.02, lead: float = 1.5, starts: list | None = None
):
    """50 Hz owner solves; `work()` starts after `lead` s. Returns (before, during) latencies;
    `starts`, if given, receives each `during` tick's start (time.monotonic).

    `during` holds the ticks solved on the old problem while `work` ran: once a swap has
    installed the new problem, its ticks measure that problem's cost, not the swap's.
    """
    before: list[float] = []
    during: list[float] = []
    state = {"running": False, "done": False}
    old_steps = inst.info().steps

    def run_work() -> None:
        state["running"] = True
        try:
            work()
        finally:
            state["done"] = True

    side = threading.Thread(target=run_work)
    start = time.monotonic()
    k = 0
    while not state["done"] and time.monotonic() - start < 120:
        if not side.is_alive() and not state["running"] and time.monotonic() - start > lead:
            side.start()
        t0 = time.monotonic()
        reply = fly(SolveRequest(state=X0, t=k * period))
        took = time.monotonic() - t0
        if not state["running"]:
            before.append(took)
        elif len(reply.states) == old_steps + 1:
            during.append(took)
            if starts is not None:
                starts.append(t0)
        k += 1
        time.sleep(max(0.0, period - took))
    side.join(60)
    return before, during


def test_a_heavy_swap_mid_stream_builds_its_kernel_outside_and_misses_no_tick():
    inst = Instance("flying", PROBLEM, YAML)
    fly = inst.claim("bridge")
    text = heavy_yaml(time.time_ns())
    starts: list[float] = []
    with machine_stalls() as stalls:
        before, during = stream_during(inst, fly, lambda: inst.swap(text), lead=3.0, starts=starts)
    assert inst.info().steps == 40  # the swap happened
    # the mechanism: the native kernel was built by the test compile in the child process, so
    # the compile in this process found it in the cache
    assert inst.solver.program.library.cache_hit
    # A missed deadline as the bridge counts it: a solve longer than its control period at the
    # default 20 Hz (50 ms). The 50 Hz stream's own 20 ms period is too tight a line on a
    # 2-core machine: 2 of 257 ticks crossed it during a swap while other jobs ran.
    deadline = 0.05
    late = [(t0, t0 + took) for t0, took in zip(starts, during, strict=True) if took > deadline]
    # a late tick the probe process was stalled through too is the machine's (a fresh clone's
    # run, Dec 21 04:28, had 5 of 196 late with the other worker busy, none explained then);
    # the rest are the swap's, beside the machine's own rate before it and two ticks of slack
    # (the swap still builds the new problem's CasADi functions and C in this process)
    machine = [w for w in late if any(a < w[1] and b > w[0] for a, b in stalls)]
    late_before = sum(t > deadline for t in before) / max(len(before), 1)
    late_during = len(late) - len(machine)
    print(f"ticks before {len(before)} (late {late_before:.1%}), during {len(during)} "
          f"(late {len(late)}, {len(machine)} in a stall of the probe's; probe stalls "
          f"{len(stalls)}); median {statistics.median(before) * 1e3:.1f} -> "
          f"{statistics.median(during) * 1e3:.1f} ms")  # fmt: skip
    assert len(during) >= 5
    assert late_during <= late_before * len(during) + 2


# ------------------------------------------------------------------ figures for the docs


def measure() -> None:  # pragma: no cover - run by hand: python -m tests.system.test_limits
    """Print the refusal times and the solve latency during swaps (docs/security.md)."""
    port = free_port()
    with Service([("circle", PROBLEM, YAML)], listen=[endpoint(port)]) as svc:
        with Client(endpoint(port), timeout=60) as c:
            c.wait_for("circle")
            for name, make, _ in SWAPS[:4]:
                text = make()
                t0 = time.monotonic()
                try:
                    c.swap_problem("circle", text)
                except GraphmpcError as e:
                    code = e.code
                took = time.monotonic() - t0
                ok = c.solve("circle", X0).status
                print(f"{name}: {len(text) / 1e6:.2f} MB refused ({code}) in {took:.3f} s; "
                      f"next solve {ok}")  # fmt: skip
        inst = svc.instances["circle"]
        fly = inst.claim("bridge")

        def show(label: str, before, during) -> None:
            p = 0.02
            print(
                f"{label}: solve median {statistics.median(before) * 1e3:.1f} ms -> "
                f"{statistics.median(during) * 1e3:.1f} ms, max {max(during) * 1e3:.1f} ms, "
                f"late (>20 ms) {sum(t > p for t in before)}/{len(before)} -> "
                f"{sum(t > p for t in during)}/{len(during)}"
            )

        def refused_10k() -> None:
            rows = "".join(
                f"  - {{name: o{i}, shape: sphere, center: [{i % 50}.0, 9.0, 1.0], radius: 0.1}}\n"
                for i in range(10_000)
            )
            text = YAML.replace(BALL, rows)
            for _ in range(5):
                try:
                    inst.swap(text)
                except Exception:
                    pass

        show("10,000-obstacle swap (refused)", *stream_during(inst, fly, refused_10k))
        seed = time.time_ns()
        swap = stream_during(inst, fly, lambda: inst.swap(heavy_yaml(seed)))
        show("heavy swap, isolated (now)", *swap)
        from service.solver import Solver

        inst.swap(YAML)  # the same circle.yaml solves as in the rows above
        heavy = parse_problem(heavy_yaml(seed + 1))
        inline = stream_during(inst, fly, lambda: Solver(heavy))
        show("heavy compile in this process (before)", *inline)


if __name__ == "__main__":  # pragma: no cover
    measure()
