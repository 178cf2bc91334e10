"""Residual heatmap and per-kind bar chart (plotly), cost / solve time / iteration time series
and the states and controls over the horizon (uPlot). Plotly figures are heavy to send and draw,
so the app redraws them at a few Hz; uPlot takes raw arrays and keeps up with the scene."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import plotly.io
import viser
import viser.uplot as uplot

from schemas.messages import Plan
from web.colors import LOG_MAX, LOG_MIN, log_residual, plotly_colorscale
from web.geometry import element_labels
from web.residuals import ResidualTable

_LAYOUT = dict(
    margin=dict(l=8, r=8, t=28, b=8),
    paper_bgcolor="rgba(0,0,0,0)",
    plot_bgcolor="rgba(0,0,0,0)",
    font=dict(size=10),
)
_CONFIG = {"displayModeBar": False, "responsive": True}
GREY = "rgb(205,205,205)"
# Plain specs carry no plotly template, so the axis styling the template would give is spelt out.
_AXIS = dict(automargin=True, ticks="", zeroline=False, showline=False, gridcolor="#e5e5e5")


class Figure:
    """A plotly figure as the plain dict plotly.js reads. viser's plotly handle only calls
    to_json() on what it is given; skipping plotly's Python-side validation makes a redraw
    ~0.3 ms instead of ~15 ms. tests/unit/test_dashboard.py checks the specs against go.Figure."""

    def __init__(self, spec: dict[str, Any]):
        self.spec = spec

    def to_json(self) -> str:
        return plotly.io.to_json(self.spec, validate=False)


def _title(text: str) -> dict[str, Any]:
    return dict(text=text, x=0.01, font=dict(size=11))


HARD_MARK = " (hard)"  # after a hard-constraint group's row label


def row_labels(table: ResidualTable) -> list[str]:
    """The heatmap's row labels: the groups, hard constraints marked."""
    return [g + HARD_MARK if table.hard(g) else g for g in table.groups]


def _cell_text(table: ResidualTable, name: str, value: float) -> str:
    if not name:
        return ""
    text = f"{name}: {value:.3g}"
    c = table.constraints.get(name)
    if c is not None:
        text += f" · hard: violation {c.violation:.3g}, λ {c.multiplier:.3g}"
    return text


def violated_spec(table: ResidualTable, labels: list[str]) -> dict[str, Any]:
    """A cross on every hard constraint the solve left violated (Solution.constraints)."""
    xs, ys, text = [], [], []
    for i, row in enumerate(table.names):
        for j, name in enumerate(row):
            c = table.constraints.get(name) if name else None
            if c is not None and c.violation > 0.0:
                xs.append(j)
                ys.append(labels[i])
                text.append(f"{name} violated by {c.violation:.3g} (λ {c.multiplier:.3g})")
    return dict(
        type="scatter",
        mode="markers",
        x=xs,
        y=ys,
        text=text,
        marker=dict(symbol="x-thin", size=7, color="black", line=dict(width=1.5)),
        hovertemplate="%{text}<extra></extra>",
        showlegend=False,
    )


def heatmap_spec(table: ResidualTable) -> dict[str, Any]:
    """Factor group × step, coloured by log10 residual. One-sided factors sitting at zero are a
    separate grey layer, so the active ones stand out as coloured cells at a glance; hard
    constraints are labelled so and a violated one is crossed out."""
    values = table.values
    hinge = np.array([table.hinge(g) for g in table.groups], dtype=bool)[:, None]
    inactive = hinge & (values == 0.0)
    shown = np.where(np.isfinite(values) & ~inactive, log_residual(values), np.nan)
    text = [
        [_cell_text(table, n, v) for n, v in zip(row, vals, strict=True)]
        for row, vals in zip(table.names, values, strict=True)
    ]
    steps = list(range(table.steps + 1))
    labels = row_labels(table)
    common = dict(type="heatmap", x=steps, y=labels, text=text, xgap=1, ygap=1)
    return dict(
        data=[
            dict(
                common,
                z=np.where(inactive, 0.0, np.nan),
                colorscale=[[0, GREY], [1, GREY]],
                showscale=False,
                hovertemplate="%{text} (inactive)<extra></extra>",
            ),
            dict(
                common,
                z=shown,
                zmin=LOG_MIN,
                zmax=LOG_MAX,
                colorscale=plotly_colorscale(),
                hovertemplate="%{text}<extra></extra>",
                colorbar=dict(
                    thickness=8,
                    len=0.9,
                    title=dict(text="log₁₀ r", side="right"),
                    tickvals=list(range(int(LOG_MIN), int(LOG_MAX) + 1)),
                ),
            ),
            violated_spec(table, labels),
        ],
        layout=dict(
            _LAYOUT,
            title=_title("whitened residual per factor and step"),
            yaxis=dict(_AXIS, autorange="reversed", type="category", showgrid=False),
            xaxis=dict(_AXIS, title=dict(text="step k", standoff=2), dtick=2, showgrid=False),
        ),
    )


def totals_spec(table: ResidualTable) -> dict[str, Any]:
    kinds = table.kinds
    active = {k: 0 for k in kinds}
    for g, cols in table.active.items():
        active[table.kind_of.get(g, g)] += len(cols)
    hover = [
        f"{k}: ½Σr² = {table.totals[k]:.4g}<br>{table.counts[k]} factors"
        + (f", {active[k]} active" if k in table.hinge_kinds else "")
        for k in kinds
    ]
    return dict(
        data=[
            dict(
                type="bar",
                x=kinds,
                y=[table.totals[k] for k in kinds],  # a log axis leaves zeros out: no bar
                marker=dict(
                    color=["rgb(215,48,39)" if active[k] else "rgb(69,117,180)" for k in kinds]
                ),
                hovertext=hover,
                hoverinfo="text",
            )
        ],
        layout=dict(
            _LAYOUT,
            title=_title("cost share per factor type (red: constraint active)"),
            yaxis=dict(_AXIS, type="log", exponentformat="power", dtick=1),
            xaxis=dict(_AXIS),
        ),
    )


class ResidualPlots:
    def __init__(self, server: viser.ViserServer):
        empty = ResidualTable([], 1, np.zeros((0, 2)), [], {}, {})
        # Adding the first plotly element ships plotly.js (~4.6 MB) to each browser: do it at
        # start-up, not on the first plan. viser 1.1 draws plotly at height = width * aspect.
        self.heatmap = server.gui.add_plotly(
            Figure(heatmap_spec(empty)), aspect=0.95, config=_CONFIG
        )
        self.totals = server.gui.add_plotly(Figure(totals_spec(empty)), aspect=0.55, config=_CONFIG)
        self.updates = 0

    def update(self, table: ResidualTable) -> None:
        self.heatmap.figure = Figure(heatmap_spec(table))
        self.totals.figure = Figure(totals_spec(table))
        self.updates += 1


# The cost spans decades (1e-3 while tracking, 1e3 while a barrier bites), so it is plotted as
# log10 on a linear axis: a log axis cannot show a zero cost and crowds its tick labels.
SERIES = (
    ("cost", "log₁₀ cost", "#d7301f"),
    ("solve_ms", "solve time (ms)", "#2c7fb8"),
    ("iterations", "iterations", "#31a354"),
)


class Timing:
    """Rolling history of the plans the dashboard rendered, one uPlot chart per quantity."""

    def __init__(self, server: viser.ViserServer, history: int = 400):
        self._t: deque[float] = deque(maxlen=history)
        self._y = {key: deque(maxlen=history) for key, *_ in SERIES}
        self.charts = {}
        for key, label, color in SERIES:
            self.charts[key] = server.gui.add_uplot(
                data=(np.zeros(2), np.zeros(2)),
                series=(
                    uplot.Series(label="t (s)"),
                    uplot.Series(label=label, stroke=color, width=1.5),
                ),
                scales={"x": uplot.Scale(time=False)},
                axes=(uplot.Axis(), uplot.Axis(size=48)),
                legend=uplot.Legend(show=True),
                height=110,
            )

    def reset(self) -> None:
        self._t.clear()
        for ys in self._y.values():
            ys.clear()

    def record(self, plan: Plan) -> None:
        if self._t and plan.t < self._t[-1]:
            self.reset()  # time went backwards: the service restarted
        self._t.append(plan.t)
        cost = plan.cost if plan.cost is not None else np.nan
        self._y["cost"].append(np.log10(max(cost, 1e-12)) if np.isfinite(cost) else np.nan)
        self._y["solve_ms"].append(plan.solve_ms)
        self._y["iterations"].append(float(plan.iterations))

    def update(self) -> None:
        if len(self._t) < 2:
            return
        t = np.array(self._t)
        for key, chart in self.charts.items():
            chart.data = (t, np.array(self._y[key], dtype=float))


# ------------------------------------------------------------------ states and controls

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2")
ANGLE = {"SO2": 0, "SE2": 2}  # which wire number is a heading θ: unwrapped, so ±π is no jump


@dataclass(frozen=True)
class HorizonSeries:
    """One chart: a state component's (or control's) elements over the horizon."""

    key: str  # "x:pose" or "u:v"
    title: str
    labels: tuple[str, ...]
    t: np.ndarray  # t_0..t_N, s
    values: np.ndarray  # (len(labels), N + 1)
    reference: np.ndarray | None  # the same for the reference window; None if it omits this

    @property
    def layout(self) -> tuple:
        return (self.key, self.labels, self.reference is not None)


def _stack(
    rows: list[list[float] | None], n: int, manifold: str | None = None
) -> np.ndarray | None:
    if any(r is None or len(r) != n for r in rows):
        return None
    out = np.asarray(rows, dtype=float).T.reshape(n, len(rows))
    if manifold in ANGLE and n > ANGLE[manifold]:
        out[ANGLE[manifold]] = np.unwrap(out[ANGLE[manifold]])
    return out


def horizon_series(
    plan: Plan, dt: float, manifolds: dict[str, str] | None = None
) -> list[HorizonSeries]:
    """Every state element over x_0..x_N (with the reference where it targets that component)
    and every control over u_0..u_N-1, held to t_N so both share one time axis."""
    manifolds = manifolds or {}
    n_states = len(plan.states)
    if n_states == 0:
        return []
    t = plan.t + dt * np.arange(n_states)
    out: list[HorizonSeries] = []
    for c, first in plan.states[0].items():
        n, man = len(first), manifolds.get(c)
        values = _stack([s.get(c) for s in plan.states], n, man)
        if values is None or n == 0:
            continue
        ref = None
        if len(plan.reference) == n_states:
            ref = _stack([r.get(c) for r in plan.reference], n, man)
        labels = tuple(element_labels(c, man, n))
        title = f"state {c}" + (f" ({man})" if man else "")
        out.append(HorizonSeries(f"x:{c}", title, labels, t, values, ref))
    if plan.controls:
        for c, first in plan.controls[0].items():
            n = len(first)
            rows = [u.get(c) for u in plan.controls]
            rows = rows + rows[-1:] * (n_states - len(rows))  # zero-order hold to t_N
            values = _stack(rows[:n_states], n)
            if values is None or n == 0:
                continue
            labels = tuple(element_labels(c, None, n))
            out.append(HorizonSeries(f"u:{c}", f"control {c}", labels, t, values, None))
    return out


class StatePlots:
    """One uPlot chart per state component and per control, over the plan's horizon: what the
    3D scene cannot show (a cart-pole's angles, a rover's speed). Made inside `container` (a
    tab); the charts are rebuilt only when the components change."""

    def __init__(self, server: viser.ViserServer, container: Any):
        self.server = server
        self.container = container
        self.charts: dict[str, Any] = {}
        self._layout: tuple | None = None
        self.updates = 0

    def update(self, plan: Plan, dt: float, manifolds: dict[str, str] | None = None) -> None:
        series = horizon_series(plan, dt, manifolds)
        layout = tuple(s.layout for s in series)
        if layout != self._layout:
            self._rebuild(series)
            self._layout = layout
        for s in series:
            data = [s.t, *s.values]
            if s.reference is not None:
                data += list(s.reference)
            self.charts[s.key].data = tuple(np.asarray(d, dtype=float) for d in data)
        self.updates += 1

    def _rebuild(self, series: list[HorizonSeries]) -> None:
        self.clear()
        with self.container:
            for s in series:
                lines = [
                    uplot.Series(label=label, stroke=PALETTE[i % len(PALETTE)], width=1.5)
                    for i, label in enumerate(s.labels)
                ]
                if s.reference is not None:
                    lines += [
                        uplot.Series(
                            label=f"{label} ref",
                            stroke=PALETTE[i % len(PALETTE)],
                            width=1.0,
                            dash=[5.0, 4.0],
                        )
                        for i, label in enumerate(s.labels)
                    ]
                data = (s.t, *s.values, *(s.reference if s.reference is not None else ()))
                self.charts[s.key] = self.server.gui.add_uplot(
                    data=tuple(np.asarray(d, dtype=float) for d in data),
                    series=(uplot.Series(label="t (s)"), *lines),
                    title=s.title,
                    scales={"x": uplot.Scale(time=False)},
                    axes=(uplot.Axis(), uplot.Axis(size=48)),
                    legend=uplot.Legend(show=True),
                    height=150,
                )

    def clear(self) -> None:
        for chart in self.charts.values():
            chart.remove()
        self.charts.clear()
        self._layout = None
