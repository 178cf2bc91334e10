"""The report's shared look: Agg backend, 1200x800 px figures, controller colours, obstacles."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

SIZE_PX = (1200, 800)
DPI = 100
LABELS = {
    "graphmpc": "graphmpc",
    "graphmpc-rti": "graphmpc, prepared (feedback phase)",
    "casadi": "IPOPT (CasADi)",
    "dfbc": "DFBC",
}
COLORS = {"graphmpc": "#1f77b4", "graphmpc-rti": "#9467bd", "casadi": "#d62728", "dfbc": "#2ca02c"}
REFERENCE = dict(color="0.45", lw=1.2, ls="--", label="reference")
OBSTACLE = dict(facecolor="#f4a582", edgecolor="#b2182b", alpha=0.6, lw=1.0)
CYLINDER = dict(hatch="//")  # cylinders drawn on top of OBSTACLE, to tell them from spheres

plt.rcParams.update(
    {
        "font.size": 10,
        "axes.titlesize": 11,
        "axes.grid": True,
        "grid.alpha": 0.3,
        "legend.fontsize": 9,
        "legend.framealpha": 0.85,
        "lines.linewidth": 1.6,
    }
)


def canvas(title: str):
    """An empty 1200x800 px figure with constrained layout and its suptitle."""
    fig = plt.figure(figsize=(SIZE_PX[0] / DPI, SIZE_PX[1] / DPI), dpi=DPI, layout="constrained")
    fig.suptitle(title, fontsize=13)
    return fig


def figure(title: str, rows: int = 1, cols: int = 1, **kw):
    """`canvas` with a rows x cols grid of axes (always a 2-D array)."""
    fig = canvas(title)
    return fig, fig.subplots(rows, cols, squeeze=False, **kw)


def save(fig, path) -> None:
    """PNG at exactly SIZE_PX (no tight bbox), palette-friendly, then close the figure."""
    fig.savefig(path, dpi=DPI, pil_kwargs={"optimize": True})
    plt.close(fig)


def sweep_colors(n: int) -> list:
    return [plt.cm.viridis(v) for v in np.linspace(0.0, 0.85, n)]


def disc(ax, centre, radius: float, margin: float | None = None, label: str | None = None, **kw):
    """An obstacle's cross-section; `margin` adds the dotted safety ring around it."""
    ax.add_patch(Circle(centre, radius, **OBSTACLE | kw, label=label))
    if margin:
        ax.add_patch(Circle(centre, radius + margin, fill=False, ls=":", ec="#b2182b", lw=1.0))


def column(ax, x: float, radius: float, z0: float, z1: float, label: str | None = None):
    """A vertical cylinder seen from the side: a hatched band from z0 to z1."""
    ax.add_patch(
        Rectangle((x - radius, z0), 2 * radius, z1 - z0, **OBSTACLE | CYLINDER, label=label)
    )


def box(ax, lo, hi, label: str | None = "geofence"):
    ax.add_patch(
        Rectangle(
            lo, hi[0] - lo[0], hi[1] - lo[1], fill=False, ec="k", lw=1.4, ls="-.", label=label
        )
    )


def top_view(ax, xlabel: str = "x [m]", ylabel: str = "y [m]") -> None:
    """Equal scales on both axes (the axes box shrinks to fit the data's limits)."""
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)


def plain_log(ax, axis: str = "y") -> None:
    """A log axis labelled 2, 5, 10, 20 rather than 2x10^0."""
    ax.set_xscale("log") if axis == "x" else ax.set_yscale("log")
    target = ax.xaxis if axis == "x" else ax.yaxis
    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    target.set_major_formatter(fmt)
    target.set_minor_formatter(
        FuncFormatter(lambda v, _: f"{v:g}" if _lead(v) in (2, 3, 5) else "")
    )


def _lead(v: float) -> int:
    return int(round(v / 10 ** np.floor(np.log10(v)))) if v > 0 else 0


def dedupe_legend(ax, **kw) -> None:
    """A legend with each label once (patches drawn per obstacle share one label)."""
    handles, labels = ax.get_legend_handles_labels()
    seen = dict(zip(labels, handles, strict=True))
    ax.legend(seen.values(), seen.keys(), **kw)
