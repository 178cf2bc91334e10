"""The dashboard's pure parts: factor names, residual tables, colours, the drop-frames mailbox,
the status text and the geometry helpers. The browser test is tests/test_dashboard_browser.py."""

from __future__ import annotations

import argparse
import math
import threading

import numpy as np
import pytest

from schemas.messages import Plan, Status
from web.colors import INACTIVE, LOG_MAX, LOG_MIN, residual_rgb
from web.feed import Channel, instance_of
from web.geometry import box_edges, plane_patch, polyline, positions
from web.names import parse, variables
from web.residuals import active_planes, active_summary, build, ranges
from web.status import Snapshot, markdown


def test_parse_names_of_the_catalogue():
    f = parse("vcbf[ball][7]")
    assert (f.kind, f.group, f.step, f.hinge) == ("vcbf", "vcbf[ball]", 7, True)
    g = parse("geofence[2][7]")
    assert (g.kind, g.group, g.step) == ("geofence", "geofence[2]", 7)
    assert parse("terminal").step is None
    assert (parse("dynamics[3]").group, parse("dynamics[3]").hinge) == ("dynamics", False)
    odd = parse("weird name")
    assert odd.kind == "weird name" and odd.step is None


def test_variables_follow_the_factor_structure():
    N = 20
    assert variables(parse("dynamics[3]"), N) == [("x", 3), ("u", 3), ("x", 4)]
    assert variables(parse("control_rate[5]"), N) == [("u", 4), ("u", 5)]
    assert variables(parse("vcbf[ball][7]"), N) == [("x", 7), ("u", 7)]
    assert variables(parse("vcbf[ball][20]"), N) == [("x", 20)]  # no u_N
    assert variables(parse("cbf[ball][7]"), N) == [("x", 7)]
    assert variables(parse("terminal"), N) == [("x", 20)]
    assert variables(parse("initial"), N) == [("x", 0)]
    assert variables(parse("control_bounds[4]"), N) == [("u", 4)]


def residuals_fixture() -> dict[str, float]:
    r = {f"dynamics[{k}]": 0.01 * (k + 1) for k in range(4)}
    r.update({f"reference[{k}]": 0.5 for k in range(1, 5)})
    r["terminal"] = 2.0
    r.update({f"vcbf[ball][{k}]": (1.5 if k in (1, 2, 4) else 0.0) for k in range(5)})
    r.update({f"geofence[0][{k}]": 0.0 for k in range(5)})
    r.update({f"geofence[3][{k}]": (0.2 if k == 0 else 0.0) for k in range(5)})
    return r


def test_residual_table_places_every_factor_once():
    r = residuals_fixture()
    t = build(r, steps=4)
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
    assert active_summary(build({"dynamics[0]": 1.0}, 1)) == "none"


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


def test_geometry_helpers():
    assert polyline(np.zeros((1, 3))).shape == (0, 2, 3)
    assert polyline(np.arange(9.0).reshape(3, 3)).shape == (2, 2, 3)
    edges = box_edges(np.zeros(3), np.ones(3))
    lengths = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1)
    assert edges.shape == (12, 2, 3) and np.allclose(lengths, 1.0)
    v, f = plane_patch(np.array([0.0, 0.0, 2.0]), 3.0, np.array([5.0, 5.0, 0.0]), 2.0)
    assert (
        np.allclose(v[:, 2], 3.0) and np.allclose(v.mean(axis=0), [5, 5, 3]) and f.shape == (2, 3)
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

    table = build(residuals_fixture(), steps=4)
    for spec in (heatmap_spec(table), totals_spec(table)):
        go.Figure(spec)  # plotly's own validation: raises on a misspelt property
        data = json.loads(Figure(spec).to_json())
        assert "NaN" not in Figure(spec).to_json()
        assert data["data"]
    heat = json.loads(Figure(heatmap_spec(table)).to_json())
    grey, colour = heat["data"]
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
    dyn = KindLayout([parse(f"dynamics[{k}]") for k in range(3)], steps, "x", 1)
    nodes, colors, idle, edges, edge_colors = dyn.draw(variables_xyz, across, np.ones(3))
    expected = (xs[:-1] + us + xs[1:]) / 3 + [0, 0, LANE_M]
    assert np.allclose(nodes, expected)
    assert edges.shape == (9, 2, 3) and edge_colors.shape == (9, 2, 3) and not idle.any()
    # Two obstacles' barriers at one step sit side by side, not on top of each other.
    cbf = KindLayout([parse("vcbf[a][1]"), parse("vcbf[b][1]")], steps, "x", 2)
    nodes, _, idle, _, _ = cbf.draw(variables_xyz, across, np.array([0.0, 0.3]))
    assert nodes[0][1] != nodes[1][1] and list(idle) == [True, False]
