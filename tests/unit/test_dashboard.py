"""The dashboard's pure parts: the factor catalogue, residual tables, colours, the drop-frames
mailbox, the status text and the geometry helpers.
The browser test is tests/system/test_dashboard_browser.py."""

from __future__ import annotations

import argparse
import math
import threading
from pathlib import Path

import numpy as np
import pytest

from schemas.messages import (
    ConstraintReport,
    FactorInfo,
    Plan,
    ProblemInfo,
    Setpoint,
    Status,
    VariableRef,
)
from web.catalogue import Catalogue, Factor
from web.colors import INACTIVE, LOG_MAX, LOG_MIN, residual_rgb
from web.feed import Channel, instance_of
from web.geometry import box_edges, plane_patch, polyline, positions
from web.residuals import active_planes, active_summary, build, ranges
from web.status import Snapshot, markdown, setpoint_text


def _info(
    name: str,
    kind: str,
    step: int,
    variables: list[tuple[str, int]],
    group: str = "",
    hinge: bool = False,
    hard: bool = False,
) -> FactorInfo:
    """A catalogue entry as a service sends it."""
    refs = [VariableRef(component=c, step=k) for c, k in variables]
    g = group or kind
    return FactorInfo(
        name=name,
        kind=kind,
        group=g,
        step=step,
        variables=refs,
        hinge=hinge,
        hard=hard,
        rows=(0, 1),
    )


def _problem_info(entries: list[FactorInfo], cid: str = "c1", steps: int = 4) -> ProblemInfo:
    return ProblemInfo(
        instance="t",
        name="t",
        yaml="",
        state={"R": "SO3", "p": "R3", "v": "R3"},
        controls={"omega": 3, "thrust": 1},
        steps=steps,
        dt=0.05,
        factors=[e.name for e in entries],
        catalogue=entries,
        catalogue_id=cid,
    )


def _xu(k: int, controls: bool = True) -> list[tuple[str, int]]:
    return [("R", k), ("p", k), ("v", k)] + ([("thrust", k)] if controls else [])


def test_catalogue_collapses_components_onto_state_and_control_nodes():
    dyn = _info("dynamics[3]", "dynamics", 3, _xu(3) + _xu(4, False) + [("omega", 3)])
    f = Factor.of(dyn, {"omega": 3, "thrust": 1})
    assert f.variables == (("x", 3), ("u", 3), ("x", 4)) and f.group == "dynamics"
    rate = _info("control_rate[5]", "control_rate", 5, [("omega", 4), ("thrust", 4), ("omega", 5)])
    assert Factor.of(rate, {"omega", "thrust"}).variables == (("u", 4), ("u", 5))
    cat = Catalogue.of(_problem_info([dyn, rate]))
    assert cat.id == "c1" and len(cat) == 2 and cat.get("terminal") is None
    assert cat.knows(["dynamics[3]"]) and not cat.knows(["dynamics[3]", "x[0]"])
    assert len(Catalogue.of(None)) == 0


def test_variables_come_from_the_service_catalogue():
    """The real circle problem's catalogue, as its Instance serves it."""
    from schemas.load import parse_problem
    from service.server.instance import Instance

    text = (Path(__file__).parents[2] / "problems" / "circle.yaml").read_text()
    info = Instance("circle", parse_problem(text, "circle"), text).info()
    cat = Catalogue.of(info)
    N = info.steps
    assert set(cat.get("dynamics[3]").variables) == {("x", 3), ("u", 3), ("x", 4)}
    assert cat.get("control_rate[5]").variables == (("u", 4), ("u", 5))
    assert set(cat.get("vcbf[ball][7]").variables) == {("x", 7), ("u", 7)}
    assert cat.get("terminal").variables == (("x", N),)
    assert cat.get("initial").variables == (("x", 0),)
    assert cat.get("control_bounds[4]").variables == (("u", 4),)
    assert cat.get("vcbf[ball][7]").hinge and not cat.get("dynamics[3]").hinge


def residuals_fixture() -> dict[str, float]:
    r = {f"dynamics[{k}]": 0.01 * (k + 1) for k in range(4)}
    r.update({f"reference[{k}]": 0.5 for k in range(1, 5)})
    r["terminal"] = 2.0
    r.update({f"vcbf[ball][{k}]": (1.5 if k in (1, 2, 4) else 0.0) for k in range(5)})
    r.update({f"geofence[0][{k}]": 0.0 for k in range(5)})
    r.update({f"geofence[3][{k}]": (0.2 if k == 0 else 0.0) for k in range(5)})
    return r


def catalogue_fixture() -> Catalogue:
    """The entries residuals_fixture's names have; geofence planes 0..3 (1 and 2 never bite)."""
    e = [_info(f"dynamics[{k}]", "dynamics", k, _xu(k) + _xu(k + 1, False)) for k in range(4)]
    e += [_info(f"reference[{k}]", "reference", k, _xu(k, False)) for k in range(1, 5)]
    e.append(_info("terminal", "terminal", 4, _xu(4, False)))
    for k in range(5):
        e.append(_info(f"vcbf[ball][{k}]", "vcbf", k, _xu(k), "vcbf[ball]", hinge=True))
        for j in range(4):
            e.append(
                _info(f"geofence[{j}][{k}]", "geofence", k, _xu(k, False), f"geofence[{j}]", True)
            )
    return Catalogue.of(_problem_info(e))


def test_residual_table_places_every_factor_once():
    r = residuals_fixture()
    t = build(r, 4, catalogue_fixture())
    assert t.groups[:3] == ["dynamics", "reference", "terminal"]
    assert t.groups.index("vcbf[ball]") < t.groups.index("geofence[0]")
    i = t.groups.index("terminal")
    assert t.values[i, 4] == 2.0 and t.names[i][4] == "terminal"
    assert math.isnan(t.values[t.groups.index("reference"), 0])  # reference starts at k = 1
    assert np.count_nonzero(~np.isnan(t.values)) == len(r)
    assert t.totals["vcbf"] == pytest.approx(0.5 * 3 * 1.5**2)
    assert t.counts["geofence"] == 10
    assert t.active == {"vcbf[ball]": [1, 2, 4], "geofence[3]": [0]}
    assert active_planes(t) == {3}
    assert active_summary(t) == "vcbf[ball] @ 1–2, 4; geofence[3] @ 0"
    assert active_summary(build({"dynamics[0]": 1.0}, 1, catalogue_fixture())) == "none"
    # A name the catalogue does not hold (a plan from a problem swapped in since) is counted.
    odd = build({"dynamics[0]": 1.0, "track[2]": 0.5}, 4, catalogue_fixture())
    assert odd.unknown == 1 and odd.groups == ["dynamics"]
    assert build(r, 4, Catalogue()).unknown == len(r)


def test_ranges():
    assert ranges([]) == ""
    assert ranges([3]) == "3"
    assert ranges([0, 1, 2, 5, 7, 8]) == "0–2, 5, 7–8"


def test_colours_are_monotone_on_a_log_scale_and_grey_when_inactive():
    r = np.array([10.0**LOG_MIN, 1e-2, 1e-1, 1.0, 10.0, 10.0**LOG_MAX])
    rgb = residual_rgb(r).astype(int)
    # Blue fades and red grows from small to large residuals.
    assert rgb[0, 2] > rgb[-1, 2] and rgb[0, 0] < rgb[-1, 0]
    assert len({tuple(c) for c in rgb}) == len(r)
    hinge = residual_rgb(np.array([0.0, 0.5]), hinge=np.array([True, True]))
    assert tuple(hinge[0]) == INACTIVE and tuple(hinge[1]) != INACTIVE
    # Non-finite residuals are drawn as the worst colour rather than crashing the frame.
    worst = residual_rgb(np.array([np.inf, np.nan, 1e9]))
    assert (worst == worst[2]).all()


def test_channel_keeps_only_the_newest_and_parses_it_once():
    ch: Channel[Status] = Channel(Status)
    assert ch.get() == (0, None)
    for i in range(100):
        ch.put(Status(instance="a", t=float(i), state="streaming").model_dump_json().encode())
    version, msg = ch.get()
    assert version == 100 and msg is not None and msg.t == 99.0
    assert ch.get()[1] is msg  # same version: no second parse
    ch.put(b"{not json")
    version, msg = ch.get()
    assert version == 101 and msg is None and "Status" in ch.error


def test_channel_put_never_waits_for_a_reader():
    ch: Channel[Status] = Channel(Status)
    payload = Status(instance="a", t=0.0, state="streaming").model_dump_json().encode()
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            ch.get()

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(5000):
            ch.put(payload)
    finally:
        stop.set()
        t.join()
    assert ch.received == 5000


def test_instance_of_key():
    assert instance_of("graphmpc/@v1/circle/plan") == "circle"
    assert instance_of("other/@v1/circle/plan") is None
    assert instance_of("graphmpc/@v1") is None


def _plan(seq: int = 7) -> Plan:
    x = {"R": [1.0, 0, 0, 0], "p": [0.0, 0.0, 1.0], "v": [0.0, 0.0, 0.0]}
    return Plan(
        status="ok",
        t=1.25,
        controls=[{"omega": [0, 0, 0], "thrust": [9.81]}],
        states=[x, x],
        reference=[x, x],
        cost=0.5,
        iterations=2,
        solve_ms=3.5,
        residuals={"dynamics[0]": 0.1},
        instance="circle",
        seq=seq,
    )


def test_status_text_names_each_fact():
    status = Status(instance="circle", t=1.0, state="failsafe", failsafe="hover", reason="stale")
    text = markdown(
        Snapshot("circle", "circle", _plan(), status, None, 49.5, 24.0, 12, True, "vcbf @ 3")
    )
    for needle in (
        "circle",
        "seq 7",
        "solve 3.50 ms",
        "49.5 Hz",
        "skipped 12",
        "FAILSAFE hover",
        "stale",
        "PAUSED",
        "vcbf @ 3",
    ):
        assert needle in text, needle
    assert "No instance" in markdown(Snapshot(None, None, None, None, None, 0, 0, 0, False, ""))


def test_status_text_shows_what_the_bridge_sent():
    rates = Setpoint(t=0.0, roll_rate_deg_s=12, pitch_rate_deg_s=-3, yaw_rate_deg_s=0, thrust=0.5)
    assert setpoint_text(rates) == "rates 12/-3/0 °/s · thrust 0.50"
    level = Setpoint(
        t=0.0,
        roll_rate_deg_s=0,
        pitch_rate_deg_s=0,
        yaw_rate_deg_s=0,
        thrust=0.45,
        source="attitude_hold",
        kind="attitude",
        roll_deg=0.0,
        pitch_deg=0.0,
        yaw_deg=90.0,
        projected=True,
    )
    assert setpoint_text(level) == "attitude 0/0/90 ° · thrust 0.45 · clipped to bounds"


def test_geometry_helpers():
    assert polyline(np.zeros((1, 3))).shape == (0, 2, 3)
    assert polyline(np.arange(9.0).reshape(3, 3)).shape == (2, 2, 3)
    edges = box_edges(np.zeros(3), np.ones(3))
    lengths = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1)
    assert edges.shape == (12, 2, 3) and np.allclose(lengths, 1.0)
    # n·p = offset with a non-unit normal: 2 z = 3 is the plane z = 1.5.
    v, f = plane_patch(np.array([0.0, 0.0, 2.0]), 3.0, np.array([5.0, 5.0, 0.0]), 2.0)
    assert (
        np.allclose(v[:, 2], 1.5) and np.allclose(v.mean(axis=0), [5, 5, 1.5]) and f.shape == (2, 3)
    )
    p = positions([{"p": [1.0, 2.0, 3.0]}, {"T": [1, 0, 0, 0, 4.0, 5.0, 6.0]}, {"R": [1, 0, 0, 0]}])
    assert np.allclose(p, [[1, 2, 3], [4, 5, 6], [0, 0, 0]])


def test_dashboard_command_arguments():
    from service.commands import dashboard

    p = argparse.ArgumentParser()
    dashboard.add_arguments(p)
    args = p.parse_args(["--connect", "tcp/127.0.0.1:9", "--instance", "c", "--port", "0"])
    assert (args.connect, args.instance, args.port, args.host) == (
        "tcp/127.0.0.1:9",
        "c",
        0,
        "127.0.0.1",
    )
    bad = p.parse_args(["--scene-hz", "0"])
    assert dashboard.main(bad) == 2


def test_plot_specs_are_valid_plotly_and_json():
    import json

    import plotly.graph_objects as go

    from web.plots import Figure, heatmap_spec, totals_spec

    table = build(residuals_fixture(), 4, catalogue_fixture())
    for spec in (heatmap_spec(table), totals_spec(table)):
        go.Figure(spec)  # plotly's own validation: raises on a misspelt property
        data = json.loads(Figure(spec).to_json())
        assert "NaN" not in Figure(spec).to_json()
        assert data["data"]
    heat = json.loads(Figure(heatmap_spec(table)).to_json())
    grey, colour, crosses = heat["data"]
    assert crosses["x"] == []  # no hard constraints here
    row = table.groups.index("vcbf[ball]")
    # Inactive hinge cells are on the grey layer only; active ones on the colour layer only.
    assert grey["z"][row][0] == 0.0 and colour["z"][row][0] is None
    assert grey["z"][row][1] is None and colour["z"][row][1] == pytest.approx(math.log10(1.5))
    assert "vcbf[ball][1]: 1.5" in colour["text"][row][1]


def test_graph_layout_puts_factors_between_their_variables():
    from web.graph_view import LANE_M, KindLayout

    steps = 3
    xs = np.array([[0.0, 0, 1], [1, 0, 1], [2, 0, 1], [3, 0, 1]])
    us = 0.5 * (xs[:-1] + xs[1:])
    variables_xyz = np.vstack([xs, us])
    across = np.tile([0.0, 1.0, 0.0], (4, 1))
    dyn = KindLayout(
        [
            Factor(f"dynamics[{k}]", "dynamics", "dynamics", k, (("x", k), ("u", k), ("x", k + 1)))
            for k in range(3)
        ],
        steps,
        "x",
        1,
    )
    nodes, colors, idle, edges, edge_colors = dyn.draw(variables_xyz, across, np.ones(3))
    expected = (xs[:-1] + us + xs[1:]) / 3 + [0, 0, LANE_M]
    assert np.allclose(nodes, expected)
    assert edges.shape == (9, 2, 3) and edge_colors.shape == (9, 2, 3) and not idle.any()
    # Two obstacles' barriers at one step sit side by side, not on top of each other.
    vcbf = [
        Factor(f"vcbf[{o}][1]", "vcbf", f"vcbf[{o}]", 1, (("x", 1), ("u", 1)), True) for o in "ab"
    ]
    cbf = KindLayout(vcbf, steps, "x", 2)
    nodes, _, idle, _, _ = cbf.draw(variables_xyz, across, np.array([0.0, 0.3]))
    assert nodes[0][1] != nodes[1][1] and list(idle) == [True, False]


# ----------------------------------------------------------------------- any model, not just p

# A rover on SE2 (web/scene.py draws it at z = 0) with a disc obstacle, a 2-D half-plane fence
# and a user-named inequality on its speed; a cart-pole with no position at all.
ROVER = """
name: rover_test
model: {type: expression, position: pose, dynamics: {pose: "[v, 0, w]"}, integrator: rk4}
state: {pose: SE2}
controls: {v: {dim: 1, min: [-0.3], max: [1.2]}, w: {dim: 1, min: [-1.5], max: [1.5]}}
horizon: {steps: 20, dt: 0.1}
reference: {type: waypoints, points: [{t: 0, position: [0, 0]}, {t: 10, position: [6, 0]}]}
factors:
  - {type: dynamics, sigma: {pose: 0.001}}
  - {type: reference, sigma: {pose: [0.2, 0.2, 1.0]}}
  - {type: control_bounds, sigma: 0.01}
  - {type: cbf, alpha: 1.0, margin: 0.2, sigma: 0.01}
  - {type: geofence, alpha: 1.0, sigma: 0.01}
  - {type: inequality, name: speed_limit, expr: v, upper: 0.6, sigma: 0.01}
obstacles: [{name: rock, shape: sphere, center: [3.0, 0.2], radius: 0.4}]
geofence: {type: halfspaces, planes: [{normal: [0.0, 1.0], offset: 2.0}]}
initial_state: {pose: [0, 0, 0.3]}
"""

CARTPOLE = """
name: cartpole_test
model:
  type: expression
  parameters: {g: 9.81, l: 0.5}
  dynamics:
    q: "dq"
    dq: "[f[0], -g / l * sin(q[1]) - f[0] / l * cos(q[1])]"
  integrator: rk4
state: {q: R2, dq: R2}
controls: {f: {dim: 1, min: [-5.0], max: [5.0]}}
horizon: {steps: 20, dt: 0.05}
reference: {type: setpoint, state: {q: [0.0, 3.14159]}}
factors:
  - {type: dynamics, sigma: {q: 0.001, dq: 0.001}}
  - {type: reference, sigma: {q: [0.5, 0.2]}}
  - {type: control_bounds, sigma: 0.01}
  - {type: inequality, name: track_limit, expr: "q[0]", upper: 1.0, lower: -1.0, sigma: 0.01}
  - {type: expression, name: effort, residual: "f", sigma: 10.0}
  - {type: barrier, name: upright, h: "1 - cos(q[1])", alpha: 1.0, sigma: 0.1}
initial_state: {q: [0, 0.1], dq: [0, 0]}
"""


def _problem(text: str):
    from schemas.load import parse_problem

    return parse_problem(text, "test")


@pytest.fixture(scope="module")
def solved():
    """name → (problem, a Plan of its first solve, the ProblemInfo its Instance serves): the
    real solver's and the real catalogue's output shapes."""
    from schemas.messages import SolveRequest
    from service.server.instance import Instance

    out = {}
    for text in (ROVER, CARTPOLE):
        problem = _problem(text)
        inst = Instance(problem.name, problem, text)
        reply = inst.solve(SolveRequest(state=dict(problem.initial_state), t=0.0))
        plan = Plan.model_validate(inst.plan(reply, seq=1).model_dump())
        out[problem.name.removesuffix("_test")] = (problem, plan, inst.info())
    return out


@pytest.fixture(scope="module")
def server():
    import viser

    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def test_generic_factors_hinge_and_connect_what_they_read(solved):
    """A user-named factor is a kind of its own; the catalogue says it is one-sided and which
    variables its expression reads (no name convention could)."""
    cart = Catalogue.of(solved["cartpole"][2])
    limit, effort, upright = (cart.get(n) for n in ("track_limit[4]", "effort[4]", "upright[4]"))
    assert (limit.kind, limit.group, limit.hinge) == ("inequality", "track_limit", True)
    assert (effort.hinge, upright.hinge) == (False, True)
    assert limit.variables == (("x", 4),)
    assert effort.variables == (("u", 4),)  # reads only the control f
    assert upright.variables == (("x", 4),)  # dh/dt reads dq, not f
    rover = Catalogue.of(solved["rover"][2])
    # The rover's pose moves with v: its CBF and geofence read u_k; speed_limit only u_k.
    assert set(rover.get("cbf[rock][3]").variables) == {("x", 3), ("u", 3)}
    assert set(rover.get("geofence[0][3]").variables) == {("x", 3), ("u", 3)}
    assert rover.get("speed_limit[3]").variables == (("u", 3),)
    assert rover.get("speed_limit[3]").hinge and rover.plane_of == {"geofence[0]": 0}


def test_residual_table_counts_a_named_inequality_as_one_sided(solved):
    from web.plots import heatmap_spec, totals_spec

    cat = Catalogue.of(solved["rover"][2])
    r = {f"speed_limit[{k}]": (0.4 if k == 2 else 0.0) for k in range(4)}
    r.update({f"dynamics[{k}]": 0.1 for k in range(3)})
    table = build(r, 3, cat)
    assert table.active == {"speed_limit": [2]} and table.hinge("speed_limit")
    assert table.kind_of["speed_limit"] == "inequality"
    assert active_summary(table) == "speed_limit @ 2"
    grey = heatmap_spec(table)["data"][0]["z"]
    assert grey[table.groups.index("speed_limit")][0] == 0.0  # inactive: on the grey layer
    hover = totals_spec(table)["data"][0]["hovertext"][table.kinds.index("inequality")]
    assert "1 active" in hover


def test_hard_constraints_are_marked_in_table_heatmap_status_and_graph(server):
    from web.graph_view import GraphView
    from web.plots import heatmap_spec

    soft = [
        _info(f"vcbf[ball][{k}]", "vcbf", k, _xu(k), "vcbf[ball]", hinge=True) for k in range(3)
    ]
    hard = [
        _info(f"cbf[post][{k}]", "cbf", k, _xu(k, False), "cbf[post]", hinge=True, hard=True)
        for k in range(3)
    ]
    cat = Catalogue.of(_problem_info(soft + hard, steps=2))
    reports = [
        ConstraintReport(name="cbf[post][0]", kind="cbf", violation=0.0, multiplier=0.0),
        ConstraintReport(name="cbf[post][1]", kind="cbf", violation=0.03, multiplier=2.5),
        ConstraintReport(name="cbf[post][2]", kind="cbf", violation=0.0, multiplier=1.0),
    ]
    r = {e.name: 0.1 for e in soft + hard}
    table = build(r, 2, cat, reports)
    assert table.hard("cbf[post]") and not table.hard("vcbf[ball]")
    spec = heatmap_spec(table)
    labels = spec["data"][1]["y"]
    assert "cbf[post] (hard)" in labels and "vcbf[ball]" in labels
    cross = spec["data"][2]
    assert (cross["x"], cross["y"]) == ([1], ["cbf[post] (hard)"])  # only the violated one
    row = labels.index("cbf[post] (hard)")
    assert "violation 0.03, λ 2.5" in spec["data"][1]["text"][row][1]
    plan = _plan()
    plan.constraints = reports
    text = markdown(Snapshot("t", "t", plan, None, None, 1.0, 1.0, 0, False, "none"))
    assert "hard constraints 3 · violated 1 · worst cbf[post][1] by 0.03 (λ 2.5)" in text
    plan.constraints = [reports[0], reports[2]]
    text = markdown(Snapshot("t", "t", plan, None, None, 1.0, 1.0, 0, False, "none"))
    assert "hard constraints 2 · violated 0 · largest λ 1 (cbf[post][2])" in text
    plan.constraints = [reports[0]]
    text = markdown(Snapshot("t", "t", plan, None, None, 1.0, 1.0, 0, False, "none"))
    assert "hard constraints 1 · violated 0 · none active" in text
    # In the 3D graph the hard ones are a layer (and toggle) of their own, drawn as sparkles.
    states = [{"R": [1.0, 0, 0, 0], "p": [float(k), 0.0, 1.0], "v": [0.0] * 3} for k in range(3)]
    graph = GraphView(server, lambda kind: True)
    graph.set_problem(None, cat)
    graph.update(states, r)
    assert set(graph.layers) == {"vcbf", "hard cbf"}
    assert graph.layers["hard cbf"].hard and graph.layers["hard cbf"].nodes.point_shape == "sparkle"


def test_a_plan_is_stale_when_its_catalogue_id_differs():
    from web.app import stale

    info = _problem_info([_info("dynamics[0]", "dynamics", 0, _xu(0))], cid="abc")
    plan = _plan()
    assert not stale(None, info)
    plan.catalogue_id = "abc"
    assert not stale(plan, info)
    plan.catalogue_id = "def"
    assert stale(plan, info)
    # an untagged plan (a publisher without the id) is judged by its factor names
    plan.catalogue_id = ""
    assert not stale(plan, info)
    plan.residuals = {"dynamics[0]": 0.1, "speed_limit[3]": 0.0}
    assert stale(plan, info)


def test_body_of_each_kind_of_state():
    from web.geometry import Body, attitude, element_labels

    se2 = Body.of({"pose": "SE2"}, "pose")
    assert (se2.dim, se2.attitude, se2.attitude_manifold) == (2, "pose", "SE2")
    p = positions([{"pose": [1.0, 2.0, 0.5]}, {"other": [9.0]}], se2)
    assert np.allclose(p, [[1, 2, 0], [0, 0, 0]])  # z = 0; a step without it at the origin
    q = attitude({"pose": [1.0, 2.0, np.pi / 2]}, se2)
    assert np.allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # heading as yaw
    se3 = Body.of({"T": "SE3"}, "T")
    assert np.allclose(positions([{"T": [1, 0, 0, 0, 4.0, 5.0, 6.0]}], se3), [[4, 5, 6]])
    quad = Body.of({"R": "SO3", "p": "R3", "v": "R3"}, "p")
    assert (quad.position, quad.attitude, quad.dim) == ("p", "R", 3)
    # v is R3 too: only the named component is the position.
    x = {"R": [1.0, 0, 0, 0], "p": [1.0, 2.0, 3.0], "v": [7.0, 8.0, 9.0]}
    assert np.allclose(positions([x], quad), positions([x]))
    planar = Body.of({"xy": "R2", "heading": "SO2"}, "xy")
    assert planar.dim == 2 and planar.attitude == "heading"
    assert np.allclose(positions([{"xy": [3.0, 4.0]}], planar), [[3, 4, 0]])
    none = Body.of({"q": "R2", "dq": "R2"}, None)
    assert none.dim == 0 and none.attitude is None
    assert np.allclose(positions([{"q": [1.0, 2.0]}], none), 0.0)
    assert element_labels("pose", "SE2", 3) == ["pose.x", "pose.y", "pose.θ"]
    assert element_labels("q", "R2", 2) == ["q[0]", "q[1]"]
    assert element_labels("f", None, 1) == ["f"]


def test_wall_patch_stands_on_a_2d_half_plane():
    from web.geometry import lift, wall_patch

    v, f, foot = wall_patch(np.array([0.0, 2.0]), 4.0, np.array([1.0, 0.0]), 6.0, (0.0, 0.5))
    assert np.allclose(v[:, 1], 2.0) and np.allclose(v[:, 0].mean(), 1.0)
    assert sorted(set(np.round(v[:, 2], 6))) == [0.0, 0.5] and f.shape == (2, 3)
    assert np.allclose(foot[0, :, 2], 0.0) and np.allclose(foot[0, :, 1], 2.0)
    assert np.allclose(lift(np.array([[1.0, 2.0]])), [[1, 2, 0]])


def test_rover_is_drawn_on_the_ground(solved, server):
    from web.graph_view import GraphView
    from web.scene import Z_FLAT, Scene

    problem, plan, info = solved["rover"]
    scene = Scene(server)
    scene.set_problem(problem, info.path, info.safety_radii)
    graph = GraphView(server, lambda kind: True)
    graph.set_problem(scene.body, Catalogue.of(info))
    scene.update(plan, None, {0})
    graph.update(plan.states, plan.residuals)
    pred = scene.predicted.points
    assert scene.predicted.visible and scene.reference.visible
    assert np.allclose(pred[:, :, 2], 0.0) and np.allclose(scene.reference.points[:, :, 2], 0.0)
    # The path moves in x (the rover drives towards x = 6): it is drawn from the pose's x, y.
    assert pred[-1, 1, 0] > pred[0, 0, 0] + 0.1
    assert np.allclose(pred[0, 0, :2], plan.states[0]["pose"][:2], atol=1e-6)
    assert abs(scene.vehicle.position[2]) < 1e-9
    theta = plan.states[0]["pose"][2]
    assert np.allclose(scene.vehicle.wxyz, [np.cos(theta / 2), 0, 0, np.sin(theta / 2)])
    assert scene.chassis.visible and not scene.arms.visible
    # The sphere is a disc in 2-D: a short cylinder on the ground at the obstacle's x, y.
    rock = scene.obstacles["rock"]
    assert rock.flat and not rock.round
    assert np.allclose(rock.body.position, [3.0, 0.2, 0.5 * sum(Z_FLAT)])
    # The fence's half-plane y <= 2 is a wall from the ground up, red while it is active.
    (wall,) = scene.fence_planes
    assert np.allclose(wall.vertices[:, 1], 2.0)
    assert np.isclose(wall.vertices[:, 2].min(), Z_FLAT[0])
    assert tuple(wall.color) == (230, 50, 50)
    # The factor graph sits on the ground path too; speed_limit ties u_k only.
    assert np.allclose(graph.states.points[:, 2], 0.0)
    assert "inequality" in graph.layers and graph.layers["inequality"].hinge
    assert "cbf" in graph.layers


def test_no_position_model_plots_states_and_draws_no_path(solved, server):
    from web.graph_view import ROW_Z, GraphView
    from web.plots import StatePlots, horizon_series
    from web.scene import Scene

    problem, plan, info = solved["cartpole"]
    assert problem.position is None
    scene = Scene(server)
    scene.set_problem(problem, info.path, info.safety_radii)
    scene.update(plan, None, set())
    assert not scene.predicted.visible and not scene.reference.visible
    assert not scene.vehicle.visible and not scene.trail.visible
    graph = GraphView(server, lambda kind: True)
    graph.set_problem(scene.body, Catalogue.of(info))
    graph.update(plan.states, plan.residuals)
    xs = graph.states.points
    assert np.allclose(xs[:, 2], ROW_Z) and np.all(np.diff(xs[:, 0]) > 0)  # a row along x
    assert {"inequality", "expression", "barrier"} <= set(graph.layers)

    series = {s.key: s for s in horizon_series(plan, problem.horizon.dt, problem.state)}
    assert set(series) == {"x:q", "x:dq", "u:f"}
    q = series["x:q"]
    assert q.labels == ("q[0]", "q[1]") and q.values.shape == (2, 21)
    assert np.allclose(q.values[:, 0], plan.states[0]["q"])
    assert np.allclose(q.t, np.arange(21) * 0.05)
    assert q.reference is not None and np.allclose(q.reference[1], 3.14159)
    assert series["x:dq"].reference is None  # the reference omits dq
    f = series["u:f"]
    assert f.values.shape == (1, 21) and f.values[0, -1] == f.values[0, -2]  # held to t_N

    with server.gui.add_folder("states") as folder:
        pass
    plots = StatePlots(server, folder)
    plots.update(plan, problem.horizon.dt, problem.state)
    assert set(plots.charts) == {"x:q", "x:dq", "u:f"}
    chart = plots.charts["x:q"]
    assert len(chart.data) == 1 + 2 + 2  # t, q[0], q[1] and their references
    first = plots.charts["x:q"]
    plots.update(plan, problem.horizon.dt, problem.state)
    assert plots.charts["x:q"] is first  # same components: the charts are only fed new data
    plots.clear()
    assert plots.charts == {}


def test_dashboard_shows_state_plots_for_models_the_scene_cannot_show(solved):
    """The app's own path: the problem arrives, then a plan is drawn."""
    import viser

    from web.app import Dashboard

    dash = Dashboard(connect="tcp/127.0.0.1:9", instance="x", port=0)
    dash.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        dash._build_page(dash.server)
        quad = _problem((Path(__file__).parents[2] / "problems" / "circle.yaml").read_text())
        for (problem, plan, info), shows in (
            (solved["cartpole"], True),
            ((quad, None, None), False),
            (solved["rover"], True),
        ):
            with dash._lock:
                dash._problem, dash._problem_info = problem, info
                dash._problem_pending = True
            dash._render_frame()
            assert (dash.states is not None) == shows, problem.name
            if plan is not None:
                dash._draw(plan, 1)
                dash._shown = plan
                dash._update_state_plots()
                assert dash.states is not None and dash.states.updates >= 1
                table = dash._table[1]
                assert np.count_nonzero(~np.isnan(table.values)) == len(plan.residuals)
                assert table.unknown == 0 and dash._catalogue.id == plan.catalogue_id != ""
        assert {"pose", "v", "w"} <= {k.split(":")[1] for k in dash.states.charts}
    finally:
        dash.server.stop()


def test_state_plots_unwrap_a_heading_across_pi():
    from web.plots import horizon_series

    thetas = [3.0, 3.1, -3.1, -3.0]
    states = [{"pose": [0.1 * k, 0.0, th]} for k, th in enumerate(thetas)]
    plan = Plan(
        status="ok",
        t=2.0,
        controls=[{"v": [1.0]}] * 3,
        states=states,
        reference=[{}] * 4,
        cost=0.0,
        iterations=1,
        solve_ms=1.0,
        residuals={},
        instance="r",
    )
    (pose, v) = horizon_series(plan, 0.5, {"pose": "SE2"})
    assert pose.labels == ("pose.x", "pose.y", "pose.θ") and pose.reference is None
    assert np.all(np.diff(pose.values[2]) > 0) and pose.values[2, -1] > np.pi
    assert np.allclose(pose.t, [2.0, 2.5, 3.0, 3.5]) and np.allclose(v.values, 1.0)
