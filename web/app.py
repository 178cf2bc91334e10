"""The dashboard: a Viser page fed by a Zenoh subscriber, for any graphmpc service on the network.

Three threads, none of which the service ever waits on: Zenoh's callbacks only store the newest
message (web.feed); a render thread draws the scene, the factor graph, the status and the time
series at a capped rate, taking whatever plan is newest; a slower thread redraws the plotly
figures, which cost milliseconds each to serialise.

    dash = Dashboard(connect="tcp/127.0.0.1:7447", instance="circle", port=0).start()
    print(dash.url)
    ...
    dash.close()
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import viser
import zenoh

from schemas.load import ProblemError, parse_problem
from schemas.messages import Plan, ProblemInfo
from schemas.problem import Problem
from web.catalogue import Catalogue
from web.colors import legend_html
from web.feed import Feed
from web.fleet import FleetClearances
from web.graph_view import GraphView
from web.plots import ResidualPlots, StatePlots, Timing
from web.residuals import ResidualTable, active_planes, active_summary, build
from web.scene import Scene
from web.status import Snapshot, StatusPanel


@dataclass
class RenderStats:
    """How the dashboard keeps up: counted over its lifetime."""

    plans_received: int = 0  # plans that arrived for the shown instance
    frames: int = 0  # scene frames drawn (each from the newest plan at that moment)
    skipped: int = 0  # plans that were replaced by a newer one before being drawn
    plot_updates: int = 0  # plotly redraws
    render_hz: float = 0.0  # recent frame rate
    seconds: float = 0.0  # from the first frame drawn to the last


class Dashboard:
    def __init__(
        self,
        connect: str = "tcp/127.0.0.1:7447",
        instance: str | None = None,
        port: int = 8080,
        host: str = "127.0.0.1",
        *,
        session: zenoh.Session | None = None,
        scene_hz: float = 25.0,
        plots_hz: float = 3.0,
    ) -> None:
        """connect: Zenoh endpoint of the service (or a router); instance: which service to show
        first (default: the first one that announces itself); port 0 picks a free port; session:
        share an open Zenoh session instead of opening a client one (for `graphmpc run`)."""
        self.feed = Feed(connect, session=session)
        self.fleet = FleetClearances(self.feed)  # the other vehicles' distances (docs/fleet.md)
        self._requested_port = port
        self._host = host
        self._instance = instance
        self._scene_period = 1.0 / scene_hz
        self._plots_period = 1.0 / plots_hz
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._paused = False
        # Scene state belongs to the render thread: other threads only raise these flags.
        self._reset_pending = False
        self._problem_pending = False
        self._problem_info: ProblemInfo | None = None
        self._problem: Problem | None = None
        self._problem_error = ""
        self._table: tuple[int, ResidualTable] | None = None
        self._shown: Plan | None = None  # the plan on screen (stays put while paused)
        self._catalogue = Catalogue()  # what each factor connects: ProblemInfo.catalogue
        self.states: StatePlots | None = None  # states over the horizon, for non-quadrotor models
        self._states_panel = None
        self._seen_version = 0
        self._frame_times: list[float] = []
        self._first_frame = 0.0
        self.stats = RenderStats()
        self.server: viser.ViserServer | None = None

    # -------------------------------------------------------------------------------- life

    def start(self) -> Dashboard:
        self.server = viser.ViserServer(host=self._host, port=self._requested_port, verbose=False)
        self._build_page(self.server)
        self.feed.open_in_background()
        for target, name in (
            (self._render_loop, "dashboard-render"),
            (self._plots_loop, "dashboard-plots"),
            (self._problem_loop, "dashboard-problem"),
            (lambda: self.fleet.run(self._stop), "dashboard-fleet"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    @property
    def port(self) -> int:
        """The port actually bound (viser moves to the next free one if asked for a taken one)."""
        assert self.server is not None, "start() first"
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self._host}:{self.port}"

    @property
    def instance(self) -> str | None:
        return self._instance

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        self.feed.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------------------------- page

    def _build_page(self, server: viser.ViserServer) -> None:
        server.gui.set_panel_label("graphmpc")
        server.gui.configure_theme(control_width="large", show_share_button=False)
        self.scene = Scene(server)
        self.graph = GraphView(server, self._add_kind_toggle)
        with server.gui.add_folder("Status"):
            self.status = StatusPanel(server, self.select, self._set_paused)
            follow = server.gui.add_checkbox("Follow vehicle", False)
            follow.on_update(lambda _: setattr(self.scene, "following", follow.value))
        with server.gui.add_folder("Timing"):
            self.timing = Timing(server)
        self._graph_folder = server.gui.add_folder("Factor graph")
        with self._graph_folder:
            server.gui.add_html(legend_html())
            self._show_vars = server.gui.add_checkbox("variables x, u", True)
            self._show_vars.on_update(lambda _: self.graph.show_variables(self._show_vars.value))
            self._toggles = {}
        server.gui.main_panel.dock_right()
        server.gui.main_panel.set_width(380)
        self._residual_panel = server.gui.add_panel()
        with self._residual_panel.add_tab("Residuals", viser.Icon.CHART_BAR):
            self.plots = ResidualPlots(server)
        self._residual_panel.dock_left()
        self._residual_panel.set_width(400)

    def _add_kind_toggle(self, kind: str) -> bool:
        """A checkbox per factor kind, made the first time a plan carries that kind."""
        assert self.server is not None
        with self._graph_folder:
            box = self.server.gui.add_checkbox(f"{kind} factors", True)
        box.on_update(lambda _: self.graph.show_kind(kind, box.value))
        self._toggles[kind] = box
        return True

    # ------------------------------------------------------------------------ interactions

    def select(self, instance: str) -> None:
        """Show another instance: its trail, history and problem start afresh."""
        with self._lock:
            if instance == self._instance:
                return
            self._instance = instance
            self._problem_info = None
            self._problem = None
            self._table = None
            self._seen_version = 0
            self._reset_pending = True

    def _set_paused(self, paused: bool) -> None:
        self._paused = paused

    # ----------------------------------------------------------------------------- threads

    def _render_loop(self) -> None:
        next_instances = 0.0
        next_timing = 0.0
        while not self._stop.is_set():
            start = time.monotonic()
            if start >= next_instances:
                names = self.feed.instances()
                if self._instance is None and names:
                    self.select(names[0])
                self.status.set_instances(names, self._instance)
                next_instances = start + 0.5
            drew = self._render_frame()
            if drew and start >= next_timing:
                self.timing.update()
                self._update_state_plots()
                next_timing = start + 0.1
            self._stop.wait(max(0.0, self._scene_period - (time.monotonic() - start)))

    def _render_frame(self) -> bool:
        with self._lock:
            reset, self._reset_pending = self._reset_pending, False
            new_problem, self._problem_pending = self._problem_pending, False
            problem, info = self._problem, self._problem_info
        if reset:
            self.scene.reset_trail()
            self.timing.reset()
        if reset or new_problem:
            if info is None:
                self.scene.set_problem(problem)
            else:
                self.scene.set_problem(problem, info.path, info.safety_radii)
            self._catalogue = Catalogue.of(info)
            self.graph.set_problem(self.scene.body, self._catalogue)
            self._show_state_plots(problem)
        if reset:
            self._shown = None
        inst = self._instance
        drew = False
        if inst is not None:
            version, plan = self.feed.channel(inst, "plan").get()
            self.stats.plans_received = version
            watched = bool(self.server and self.server.get_clients())
            if plan is not None and version != self._seen_version:
                if not self._paused and watched:
                    if self._seen_version and version > self._seen_version:
                        self.stats.skipped += version - self._seen_version - 1
                    self._draw(plan, version)
                    self._shown = plan
                    drew = True
                # Paused, or no browser to draw for: plans are passed over on purpose, not
                # counted as skipped; a browser that connects gets the newest at once.
                self._seen_version = version
        self._render_status(inst, self._shown)
        return drew

    def _draw(self, plan: Plan, version: int) -> None:
        assert self.server is not None
        table = build(plan.residuals, len(plan.states) - 1, self._catalogue, plan.constraints)
        planes = active_planes(table)
        setpoint = self.feed.channel(self._instance or plan.instance, "setpoint").get()[1]
        with self.server.atomic():
            self.scene.update(plan, setpoint, planes)
            self.scene.update_fleet(self.fleet.paths(self._instance or plan.instance))
            self.graph.update(plan.states, plan.residuals)
        self.timing.record(plan)
        with self._lock:
            self._table = (version, table)
        now = time.monotonic()
        self._frame_times = [t for t in self._frame_times if now - t < 2.0] + [now]
        if self.stats.frames == 0:
            self._first_frame = now
        self.stats.frames += 1
        self.stats.seconds = now - self._first_frame
        if len(self._frame_times) >= 2:
            span = self._frame_times[-1] - self._frame_times[0]
            self.stats.render_hz = (len(self._frame_times) - 1) / max(span, 1e-6)

    def _show_state_plots(self, problem: Problem | None) -> None:
        """A States panel below the residuals for any model but the quadrotor presets: the
        scene shows a quadrotor's whole state, not a cart-pole's angles or a rover's speed."""
        want = problem is not None and (problem.preset is None or problem.position is None)
        if want and self.states is None:
            assert self.server is not None
            self._states_panel = self.server.gui.add_panel()
            tab = self._states_panel.add_tab("States", viser.Icon.CHART_LINE)
            self._states_panel.dock_below(self._residual_panel)
            self.states = StatePlots(self.server, tab)
        elif not want and self.states is not None:
            self.states.clear()
            self._states_panel.remove()
            self.states = self._states_panel = None

    def _update_state_plots(self) -> None:
        problem, plan = self._problem, self._shown
        if self.states is None or problem is None or plan is None:
            return
        self.states.update(plan, problem.horizon.dt, problem.state)

    def _render_status(self, inst: str | None, plan: Plan | None) -> None:
        if inst is None:
            self.status.render(
                Snapshot(None, None, None, None, None, 0, 0, 0, self._paused, "", self.feed.error)
            )
            return
        plan_ch = self.feed.channel(inst, "plan")
        table = self._table[1] if self._table else None
        now = time.monotonic()
        if self._frame_times and now - self._frame_times[-1] > 2.0:
            self.stats.render_hz = 0.0
        info = self._problem_info
        self.status.render(
            Snapshot(
                instance=inst,
                problem=info.name if info else None,
                plan=plan,
                status=self.feed.channel(inst, "status").get()[1],
                setpoint=self.feed.channel(inst, "setpoint").get()[1],
                plan_hz=plan_ch.rate_hz(),
                render_hz=self.stats.render_hz,
                dropped=self.stats.skipped,
                paused=self._paused,
                active=active_summary(table) if table else "none",
                error=self.feed.error or plan_ch.error or self._problem_error or _unknown(table),
                fleet=self.fleet.line(inst),
            )
        )

    def _plots_loop(self) -> None:
        drawn = 0
        while not self._stop.wait(self._plots_period):
            with self._lock:
                current = self._table
            if current is None or current[0] == drawn:
                continue
            drawn = current[0]
            self.plots.update(current[1])
            self.stats.plot_updates += 1

    def _problem_loop(self) -> None:
        """Ask the service for its problem (catalogue, geofence, model constants, name) until it
        answers, and again when a plan says another problem is in force (a swap)."""
        fetched = 0.0
        while not self._stop.wait(0.5):
            inst = self._instance
            if inst is None:
                continue
            info = self._problem_info
            if info is not None:
                plan = self.feed.channel(inst, "plan").get()[1]
                if not stale(plan, info) or time.monotonic() - fetched < 2.0:
                    continue
            fetched = time.monotonic()
            got = self.feed.problem(inst, timeout=2.0)
            if got is None or inst != self._instance:
                self._stop.wait(1.0)
                continue
            try:
                problem = parse_problem(got.yaml, f"{inst}/problem")
                self._problem_error = ""
            except ProblemError as e:
                problem = None
                self._problem_error = str(e).splitlines()[0]
            with self._lock:
                if inst != self._instance:
                    continue
                self._problem_info, self._problem = got, problem
                self._problem_pending = True


def stale(plan: Plan | None, info: ProblemInfo) -> bool:
    """Whether a plan comes from another problem than `info`: its catalogue_id differs. A plan
    without one (a publisher that does not tag its plans) is stale when it reports a factor
    the catalogue does not hold."""
    if plan is None:
        return False
    if plan.catalogue_id:
        return plan.catalogue_id != info.catalogue_id
    return not set(plan.residuals) <= set(info.factors)


def _unknown(table: ResidualTable | None) -> str:
    if table is None or not table.unknown:
        return ""
    return f"{table.unknown} residuals not in the catalogue, not drawn (fetching the problem)"
