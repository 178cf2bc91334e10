"""Issue 15, a new user's first hour: each finding that is not covered by test_readme.py,
test_problem_doc.py or test_cli_bad_input.py."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from schemas.load import parse_problem
from schemas.messages import OK_STATUSES, USABLE_STATUSES
from schemas.problem import Problem
from service.lint import lint
from service.solver import Solver

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(120)


def _circle(edit=None) -> dict:
    data = yaml.safe_load((ROOT / "problems/circle.yaml").read_text())
    if edit:
        edit(data)
    return data


def _wrong_fence(data: dict) -> None:
    """The issue's geofence: the normal points the wrong way and excludes the start (x = 2)."""
    data["geofence"] = {"type": "halfspaces", "planes": [{"normal": [1, 0, 0], "offset": -1.0}]}
    data["factors"].append({"type": "geofence", "alpha": 2.0, "margin": 0.1, "sigma": 0.01})


# ------------------------------------------------------------------- finding 2: union errors
def test_a_wrong_waypoints_block_names_the_fields_of_the_branch_meant() -> None:
    data = yaml.safe_load((ROOT / "problems/rover.yaml").read_text())
    data["reference"] = {"type": "waypoints", "waypoints": [{"t": 0.0, "position": [0, 0]}]}
    with pytest.raises(Exception) as e:
        parse_problem(yaml.safe_dump(data), "rover.yaml")
    assert e.value.lines == [
        "reference.points: Field required",
        "reference.waypoints: Extra inputs are not permitted",
    ]


def test_an_unknown_obstacle_lists_the_known_ones() -> None:
    def edit(d):
        d["factors"][6]["obstacles"] = ["bal"]

    with pytest.raises(Exception) as e:
        parse_problem(yaml.safe_dump(_circle(edit)))
    assert e.value.lines == ["factors[6].obstacles: unknown obstacle 'bal' (known: ball)"]


# --------------------------------------------------------------- finding 3: check warns
def test_lint_flags_a_start_outside_the_geofence_naming_the_field() -> None:
    warnings = lint(Problem.model_validate(_circle(_wrong_fence)))
    paths = [w.path for w in warnings]
    assert "initial_state.p" in paths and "reference.circle" in paths
    text = str(warnings[0])
    assert "geofence.planes[0]" in text and "normal . p <=" in text


def test_lint_flags_a_start_inside_an_obstacle_and_a_control_reference_out_of_bounds() -> None:
    def edit(d):
        d["obstacles"][0]["center"] = [2.0, 0.3, 1.0]  # 0.3 m from the start; safety 0.5 m
        d["controls"]["thrust"]["reference"] = [30.0]  # max 25

    paths = [w.path for w in lint(Problem.model_validate(_circle(edit)))]
    assert "initial_state.p" in paths and "controls.thrust.reference[0]" in paths


def test_lint_is_quiet_on_a_clean_problem() -> None:
    assert lint(Problem.model_validate(yaml.safe_load(open(ROOT / "problems/hover.yaml")))) == []


def test_check_warns_on_stderr_exit_0_and_exit_2_with_strict(tmp_path) -> None:
    path = tmp_path / "fence.yaml"
    path.write_text(yaml.safe_dump(_circle(_wrong_fence)))
    cmd = [sys.executable, "-m", "service.cli", "check", "--no-compile", str(path)]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert f"{path}: warning: initial_state.p:" in res.stderr
    strict = subprocess.run([*cmd, "--strict"], cwd=ROOT, capture_output=True, text=True)
    assert strict.returncode == 2


# ------------------------------------------------------ finding 3: constraint_violation
def test_a_violated_geofence_is_not_ok() -> None:
    problem = Problem.model_validate(_circle(_wrong_fence))
    sol = Solver(problem).solve(problem.initial_state, 0.0)
    assert sol.status == "constraint_violation"
    assert "geofence[0]" in sol.message and "control_bounds" in sol.message
    assert sol.status not in OK_STATUSES and sol.status in USABLE_STATUSES
    assert sol.controls  # the best control is still there, for the bridge to fly


def test_violation_is_measured_unwhitened_in_the_constraints_units() -> None:
    """A body rate 0.39 rad/s beyond its bound is 0.39 whatever control_bounds' sigma is."""
    problem = Problem.model_validate(_circle(_wrong_fence))
    solver = Solver(problem)
    solver.solve(problem.initial_state, 0.0)

    top, worst = solver._hinges.worst(solver.program.residual, 1e-3)
    omega = np.array([u["omega"] for u in solver.solve(problem.initial_state, 0.0).controls])
    excess = float(np.max(np.abs(omega)) - 3.0)
    name, value = next((n, v) for n, v in worst if n.startswith("control_bounds"))
    assert top >= value >= excess * 0.5 > 0


def test_a_loose_tolerance_lets_the_same_solve_through() -> None:
    def edit(d):
        _wrong_fence(d)
        d["solver"]["violation_tolerance"] = 1e6
        # started outside its fence, the tick ends off its model too (0.06, measured): that
        # check has its own tolerance
        d["solver"]["dynamics_tolerance"] = 1e6

    problem = Problem.model_validate(_circle(edit))
    assert Solver(problem).solve(problem.initial_state, 0.0).status == "ok"


def test_the_shipped_circle_starts_ok() -> None:
    problem = Problem.model_validate(_circle())
    assert Solver(problem).solve(problem.initial_state, 0.0).status == "ok"


# -------------------------------------------- finding 4: solve queries reach the dashboard
def test_a_solve_query_is_published_as_a_plan() -> None:
    from clients import Client
    from tests.system.zenoh_helpers import CIRCLE, endpoint, free_port, serve

    port = free_port()
    x0 = {"R": [1, 0, 0, 0], "p": [2, 0, 1], "v": [0, 1.5, 0]}
    with serve(str(CIRCLE), "--listen", endpoint(port), "--log", "warning"):
        with Client(endpoint(port), timeout=20.0) as c:
            c.wait_for("circle", timeout=60.0)
            got, done = [], threading.Event()

            def on_plan(plan) -> None:
                got.append(plan)
                done.set()

            sub = c.subscribe_plan("circle", on_plan)
            try:
                for _ in range(10):  # the subscription needs a moment to reach the service
                    reply = c.solve("circle", x0, t=0.0)
                    if done.wait(1.0):
                        break
            finally:
                sub.close() if hasattr(sub, "close") else sub.undeclare()
    assert got, "no plan for a one-shot solve"
    assert got[0].seq == 0 and got[0].instance == "circle"
    assert got[0].status == reply.status


def test_the_dashboard_scene_shows_the_problem_before_any_plan() -> None:
    import viser

    from service.lint import path_samples, safety_radii
    from web.scene import Scene

    problem = Problem.model_validate(yaml.safe_load(open(ROOT / "problems/multi_obstacle.yaml")))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = Scene(server)
        scene.set_problem(problem, path_samples(problem), safety_radii(problem))
        assert set(scene.obstacles) == {o.name for o in problem.obstacles}
        assert scene.path.visible and len(scene.path.points) > 10
        assert scene.fence.visible
    finally:
        server.stop()


def test_the_waiting_status_says_where_plans_come_from() -> None:
    from web.status import Snapshot, markdown

    snap = Snapshot(
        instance="circle",
        problem="circle",
        plan=None,
        status=None,
        setpoint=None,
        plan_hz=0.0,
        render_hz=0.0,
        dropped=0,
        paused=False,
        active="",
    )
    assert "web.loadgen" in markdown(snap)


# ----------------------------------------------------------------- finding 6: Rust, state
def test_the_readme_rust_command_builds_into_the_cache_and_shows_a_state_file() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "CARGO_TARGET_DIR=~/.cache/graphmpc/cargo-target cargo run --release" in readme
    assert '{"R": [1, 0, 0, 0], "p": [2.0, 0.0, 1.0], "v": [0.0, 1.5, 0.0]}' in readme
    state = (ROOT / "examples/state.json").read_text()
    problem = Problem.model_validate(_circle())
    import json

    assert Solver(problem).solve(json.loads(state), 0.0).status in OK_STATUSES


# -------------------------------------------------------------------- finding 7: smaller
def _help(*argv: str) -> str:
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", *argv, "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    return " ".join(res.stdout.split())


def test_help_texts_state_defaults() -> None:
    serve = _help("serve")
    assert "session mode (default peer)" in serve and "log level (default info)" in serve
    assert "(default hover)" in serve
    assert "default problems/circle.yaml" in _help("run")
    bench = _help("bench")
    assert "horizon=10,20,40" in bench and "obstacles=0,1,4,16" in bench


def test_bench_prints_a_dash_for_no_clearance_and_one_bar_per_controller() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", "bench", "problems/hover.yaml", "--ticks", "3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    row = next(ln for ln in res.stdout.splitlines() if ln.strip().startswith("graphmpc"))
    assert "nan" not in row and " - " in row
    assert "/6" not in res.stderr  # the bar counts --ticks per controller, not the sum
