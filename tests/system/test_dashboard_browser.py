"""The dashboard in a real browser against a real service.

`graphmpc serve problems/circle.yaml` on a free port; a simulated quadrotor closes the loop over
Zenoh at 50 Hz (web.loadgen) so plans flow; the dashboard runs in-process on a free port; headless
Chromium loads it. Every process is ours and is stopped by PID or handle at the end.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import time
import urllib.request

import numpy as np
import pytest
import zenoh

from tests.system.browser_helpers import (
    ROOT,
    body_text,
    canvas_shot,
    chromium_page,
    hide_notifications,
    image_stats,
    need_browser,
    plotly_data,
    save_screenshot,
    seq_shown,
    three_canvas,
    uplot_pixels,
    wait_for,
)
from tests.system.zenoh_helpers import CIRCLE, Proc, endpoint, free_port, serve
from web.feed import client_config

pytestmark = pytest.mark.timeout(240)

# plotly.js (~4.6 MB) travels over the websocket and is parsed by a software-rendering browser
# on a shared 2-core machine: the first figure can take a while.
PLOTLY_TIMEOUT = 90.0


@pytest.fixture(scope="module")
def live():
    need_browser()
    from web.app import Dashboard
    from web.loadgen import StateStreamer

    port = free_port()
    with serve(str(CIRCLE), "--listen", endpoint(port)):
        streamer = StateStreamer(endpoint(port), "circle", rate=50.0, seconds=180.0).start()
        dash = Dashboard(connect=endpoint(port), port=0).start()  # instance found by liveliness
        try:
            with chromium_page() as (page, console):
                page.goto(dash.url)
                yield dash, page, console, endpoint(port)
        finally:
            dash.close()
            streamer.close()


def test_status_updates_live(live):
    dash, page, _, _ = live
    first = wait_for(lambda: seq_shown(page), 60, "a plan seq in the status panel")
    assert "instance circle" in body_text(page)
    wait_for(lambda: "problem circle" in body_text(page), 30, "the problem name")
    later = wait_for(lambda: (s := seq_shown(page)) and s > first and s, 20, "seq to advance")
    assert later > first
    # any status a flown plan has (a circle tick bends its soft vCBF on ~29 % of ticks and
    # then says constraint_violation: the panel shows it as it is)
    status = r"solver (ok|converged|max_iterations|deadline|constraint_violation)"
    assert re.search(status, body_text(page))
    assert re.search(r"plans \d+\.\d Hz", body_text(page))
    # The graph and the table are drawn from the service's catalogue, the one the plans name.
    wait_for(lambda: dash._catalogue.id, 30, "the catalogue")
    assert dash._catalogue.id == dash._problem_info.catalogue_id == dash._shown.catalogue_id
    assert dash._table[1].unknown == 0


def test_plots_exist_and_change(live):
    _, page, _, _ = live
    wait_for(lambda: page.locator(".js-plotly-plot").count() >= 2, PLOTLY_TIMEOUT, "plotly figures")
    rows = "() => (document.querySelectorAll('.js-plotly-plot')[0].data[1].y || []).length"
    wait_for(lambda: page.evaluate(rows) > 0, 30, "heatmap rows")
    heat = plotly_data(page, 0)
    wait_for(lambda: plotly_data(page, 0) != heat, 30, "the heatmap to change")
    wait_for(lambda: page.locator(".uplot").count() >= 3, 30, "three uPlot time series")
    before = uplot_pixels(page, 0)
    wait_for(lambda: uplot_pixels(page, 0) != before, 20, "the cost time series to redraw")
    # The heatmap's rows are the factor groups of the circle problem.
    rows = page.evaluate(
        "() => JSON.stringify(document.querySelectorAll('.js-plotly-plot')[0].data[1].y)"
    )
    for group in ("dynamics", "reference", "vcbf[ball]", "control_bounds"):
        assert f'"{group}"' in rows


def test_hover_names_the_factor_and_its_value(live):
    dash, page, _, _ = live
    wait_for(lambda: page.locator(".js-plotly-plot").count() >= 2, PLOTLY_TIMEOUT, "plotly")
    drag = page.locator(".js-plotly-plot").first.locator(".nsewdrag").first
    box = wait_for(lambda: drag.bounding_box(), 20, "the heatmap's plot area")
    label = re.compile(r"([a-z_]+(?:\[[^\]]+\])*): ([-+0-9.e]+)")
    probes = [(fx, fy) for fy in (0.1, 0.3, 0.5, 0.7) for fx in (0.3, 0.6)]

    def hovered() -> re.Match | None:
        for fx, fy in probes:
            page.mouse.move(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)
            texts = page.evaluate(
                "() => [...document.querySelectorAll('.hoverlayer')].map(h => h.textContent)"
            )
            m = next((m for t in texts if (m := label.search(t or ""))), None)
            if m:
                return m
        return None

    m = wait_for(hovered, 30, "a hover label naming a factor")
    plan = dash.feed.channel("circle", "plan").get()[1]
    assert m.group(1) in plan.residuals  # a real factor name, e.g. dynamics[6]
    float(m.group(2))


def test_3d_canvas_renders_the_scene(live):
    _, page, _, _ = live
    box = wait_for(lambda: three_canvas(page), 30, "the three.js canvas")
    assert box["width"] > 300 and box["height"] > 300
    std, colours = wait_for(
        lambda: (s := image_stats(canvas_shot(page, box))) and s[1] > 50 and s, 30, "a drawn scene"
    )
    assert std > 5.0
    a = canvas_shot(page, box)
    wait_for(lambda: canvas_shot(page, box) != a, 20, "the vehicle to move on screen")


def test_pause_freezes_the_view_and_resume_continues(live):
    _, page, _, _ = live
    wait_for(lambda: seq_shown(page), 60, "a plan")
    page.get_by_role("button", name="Pause").click()
    wait_for(lambda: "PAUSED" in body_text(page), 10, "the paused marker")
    frozen = seq_shown(page)
    time.sleep(1.5)
    assert seq_shown(page) == frozen
    page.get_by_role("button", name="Resume").click()
    wait_for(lambda: (s := seq_shown(page)) and s > frozen, 20, "plans to show again")
    assert "PAUSED" not in body_text(page)


def test_factor_toggle_hides_that_kind_in_the_scene(live):
    dash, page, _, _ = live
    wait_for(lambda: "dynamics" in dash.graph.layers, 30, "dynamics factors drawn")
    label = page.locator("label", has_text="dynamics factors")
    label.click()
    wait_for(lambda: not dash.graph.layers["dynamics"].visible, 10, "dynamics hidden")
    assert not dash.graph.layers["dynamics"].nodes.visible
    label.click()
    wait_for(lambda: dash.graph.layers["dynamics"].visible, 10, "dynamics shown again")


@pytest.mark.slow
def test_follow_keeps_the_camera_on_the_plan(live):
    dash, page, _, _ = live
    wait_for(lambda: dash.server.get_clients(), 10, "the browser connected")
    clients = dash.server.get_clients()
    client = clients[max(clients)]  # the newest: see the screenshot test
    page.locator("label", has_text="Follow vehicle").click()
    try:
        wait_for(lambda: dash.scene.following, 10, "follow mode on")

        def on_plan() -> bool:
            plan = dash._shown
            mid = np.array(plan.states[len(plan.states) // 2]["p"])
            return float(np.linalg.norm(client.camera.look_at - mid)) < 0.5

        wait_for(on_plan, 10, "the camera looking at the middle of the plan")
        first = np.array(client.camera.look_at)
        wait_for(lambda: np.linalg.norm(client.camera.look_at - first) > 0.3, 10, "it to move")
    finally:
        page.locator("label", has_text="Follow vehicle").click()
    wait_for(lambda: not dash.scene.following, 10, "follow mode off")
    time.sleep(0.5)  # let the last camera moves settle before other tests look


@pytest.mark.slow
def test_instance_selector_lists_services_by_liveliness(live):
    dash, page, _, connect = live
    session = zenoh.open(client_config(connect))
    token = session.liveliness().declare_token("graphmpc/@v1/ghost/alive")
    try:
        wait_for(lambda: "ghost" in dash.status.selector.options, 20, "ghost in the selector")
        page.get_by_role("combobox", name="Instance").click()
        page.get_by_role("option", name="ghost").click()
        wait_for(lambda: "instance ghost" in body_text(page), 10, "the ghost instance shown")
        assert "waiting for the first plan" in body_text(page)
        page.get_by_role("combobox", name="Instance").click()
        page.get_by_role("option", name="circle").click()
        wait_for(lambda: "instance circle" in body_text(page), 10, "back to circle")
        wait_for(lambda: seq_shown(page), 20, "circle's plans again")
    finally:
        token.undeclare()
        session.close()
    wait_for(lambda: "ghost" not in dash.status.selector.options, 20, "ghost gone")


def test_no_console_errors_and_screenshot(live):
    dash, page, console, _ = live
    wait_for(lambda: page.locator(".js-plotly-plot").count() >= 2, PLOTLY_TIMEOUT, "plotly")
    wait_for(lambda: seq_shown(page), 30, "a plan")
    hide_notifications(page)
    # Capturing a 1600x1000 software-rendered page takes a second or two, in which the vehicle
    # flies metres: freeze the view first (the picture then also shows the pause at work), then
    # bring the camera to the plan from outside the circle and above (a one-second horizon is
    # ~1.5 m of a 4 m circle).
    page.get_by_role("button", name="Pause").click()
    wait_for(lambda: seq_shown(page) == dash._shown.seq, 20, "the page showing the frozen plan")
    plan = dash._shown
    mid = np.array(plan.states[len(plan.states) // 2]["p"])
    out = np.array([mid[0], mid[1], 0.0]) / max(np.hypot(mid[0], mid[1]), 1e-6)
    eye = mid + 2.0 * out + np.array([0.0, 0.0, 1.2])

    def aimed() -> bool:
        # The newest client is the page (a websocket that dropped reconnects as a new client).
        clients = dash.server.get_clients()
        client = clients[max(clients)]
        client.camera.position = eye
        client.camera.look_at = mid
        time.sleep(0.6)  # the browser eases the camera over and reports its pose back
        return bool(
            np.linalg.norm(client.camera.position - eye) < 0.3
            and np.linalg.norm(client.camera.look_at - mid) < 0.3
        )

    wait_for(aimed, 20, "the camera on the plan")
    path = save_screenshot(page)
    page.get_by_role("button", name="Resume").click()
    assert path.stat().st_size > 50_000
    if os.environ.get("GRAPHMPC_DOCS_SCREENSHOT"):
        shutil.copy(path, ROOT / "docs" / "dashboard.png")
    # Frames are drawn from the newest plan, never more than arrived.
    s = dash.stats
    print(f"\ndashboard: {s}; browser clients: {sorted(dash.server.get_clients())}")
    assert 0 < s.frames <= s.plans_received
    assert s.frames + s.skipped <= s.plans_received
    assert console.errors == []


def test_a_swap_is_seen_through_the_plans_catalogue_id(live):
    """A swap changes ProblemInfo.catalogue_id; the plans carry the new id and the dashboard
    refetches the problem (here the obstacle moves: the graph is the same, the scene is not)."""
    from clients import Client

    dash, page, _, connect = live
    wait_for(lambda: dash._catalogue.id, 30, "the catalogue")
    original = CIRCLE.read_text()
    moved = original.replace("center: [0.0, 2.0, 1.0]", "center: [0.0, 2.6, 1.0]")
    assert moved != original
    old_id = dash._catalogue.id
    with Client(connect) as client:
        try:
            # a new problem compiles a new native kernel: seconds on a busy machine
            new = client.swap_problem("circle", moved, timeout=120.0)
            assert new.catalogue_id != old_id
            wait_for(lambda: dash._catalogue.id == new.catalogue_id, 30, "the new catalogue")
            assert dash._problem.obstacles[0].center[1] == 2.6
            wait_for(
                lambda: (p := dash._shown) is not None and p.catalogue_id == new.catalogue_id,
                30,
                "a plan of the new problem on screen",
            )
            assert dash._table[1].unknown == 0
        finally:
            back = client.swap_problem("circle", original, timeout=120.0)
    assert back.catalogue_id == old_id  # the same YAML is the same problem
    wait_for(lambda: dash._catalogue.id == old_id, 30, "the original catalogue again")


@pytest.mark.slow
def test_dashboard_command_prints_the_real_port():
    need_browser()
    zport = free_port()
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    busy = taken.getsockname()[1]
    with serve(str(CIRCLE), "--listen", endpoint(zport)):
        proc = Proc(["dashboard", "--connect", endpoint(zport), "--port", str(busy)])
        try:
            line = proc.wait_line("graphmpc dashboard: http://", timeout=60)
            url = re.search(r"http://[0-9.]+:(\d+)", line)
            assert url and int(url.group(1)) != busy  # viser moved on; we report where
            html = urllib.request.urlopen(url.group(0), timeout=10).read().decode()
            assert "<html" in html.lower()
        finally:
            assert proc.stop() == 0
            taken.close()


@pytest.mark.slow
def test_rover_shows_its_states_and_draws_on_the_ground(live, tmp_path):
    """A model the simulator does not know (a rover on SE2): web.loadgen follows the plan, the
    scene draws the path at z = 0, and a States panel plots pose, v and w over the horizon.
    Its CBF is made a hard constraint: the heatmap labels its rows so and the 3D graph draws
    it in a layer of its own. A second page of the module's browser (Playwright's sync API
    allows one at a time)."""
    from tests.system.browser_helpers import Console
    from web.app import Dashboard
    from web.loadgen import PlanFollower, StateStreamer

    port = free_port()
    text = (ROOT / "problems" / "rover.yaml").read_text()
    hard = text.replace(
        "{type: cbf, alpha: 2.0, margin: 0.15, sigma: 0.02}",
        "{type: cbf, alpha: 2.0, margin: 0.15, sigma: 0.02, hard: true}",
    )
    assert hard != text
    (tmp_path / "rover.yaml").write_text(hard)
    with serve(str(tmp_path / "rover.yaml"), "--listen", endpoint(port)):
        streamer = StateStreamer(endpoint(port), "rover", rate=20.0, seconds=120.0).start()
        assert isinstance(streamer.plant, PlanFollower)
        dash = Dashboard(connect=endpoint(port), instance="rover", port=0).start()
        try:
            page = live[1].context.browser.new_page(viewport={"width": 1600, "height": 1000})
            try:
                console = Console(page)
                page.goto(dash.url)
                wait_for(lambda: "problem rover" in body_text(page), 60, "the problem name")
                wait_for(lambda: dash.states is not None, 30, "the States panel")
                # Three timing charts and one per state component and control: pose, v, w.
                wait_for(lambda: page.locator(".uplot").count() >= 6, 60, "the state plots")
                assert "state pose (SE2)" in body_text(page) and "control w" in body_text(page)
                first = wait_for(lambda: seq_shown(page), 30, "a plan")
                wait_for(lambda: (s := seq_shown(page)) and s > first, 20, "seq to advance")
                plan = dash._shown
                assert np.allclose(dash.scene.predicted.points[:, :, 2], 0.0)
                assert dash.scene.vehicle.position[2] == 0.0
                x = [s["pose"][0] for s in plan.states]
                assert max(x) > 0.05  # it drives: the path is drawn from the pose
                assert plan.constraints and all(c.kind == "cbf" for c in plan.constraints)
                wait_for(lambda: "hard cbf" in dash.graph.layers, 30, "the hard CBF layer")
                assert dash.graph.layers["hard cbf"].hard and "cbf" not in dash.graph.layers
                assert "hard constraints" in body_text(page)
                wait_for(
                    lambda: page.locator(".js-plotly-plot").count() >= 2, PLOTLY_TIMEOUT, "plotly"
                )
                labels = (
                    "() => JSON.stringify("
                    "document.querySelectorAll('.js-plotly-plot')[0].data[1].y)"
                )
                wait_for(
                    lambda: '"cbf[rock] (hard)"' in page.evaluate(labels), 30, "hard rows labelled"
                )
                box = wait_for(lambda: three_canvas(page), 30, "the three.js canvas")
                wait_for(lambda: image_stats(canvas_shot(page, box))[1] > 50, 30, "a drawn scene")
                hide_notifications(page)
                save_screenshot(page, "rover_dashboard.png")
                assert console.errors == []
            finally:
                page.close()
        finally:
            dash.close()
            streamer.close()
