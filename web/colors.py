"""One log-scale colour map for whitened residuals, shared by the 3D graph and the heatmap, so a
colour means the same residual everywhere on the page."""

from __future__ import annotations

import numpy as np

# Whitened residuals are in standard deviations: 1e-3 is "met", 1 is "one sigma off", beyond 1e2
# something is badly violated. Fixed decades keep colours comparable from plan to plan.
LOG_MIN = -3.0
LOG_MAX = 2.0

# Blue (small) → pale yellow → dark red (large), RdYlBu reversed: readable on a white background.
STOPS = np.array(
    [
        [49, 54, 149],
        [69, 117, 180],
        [116, 173, 209],
        [254, 224, 144],
        [244, 109, 67],
        [165, 0, 38],
    ],
    dtype=float,
)
INACTIVE = (170, 170, 170)  # a one-sided factor at exactly zero: the constraint is not active


def log_residual(r: np.ndarray) -> np.ndarray:
    """log10 of the residual clamped into the map's range; zeros map to the bottom."""
    r = np.asarray(r, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.log10(np.where(r > 0, r, 10.0**LOG_MIN))
    out[~np.isfinite(r)] = LOG_MAX  # a solver that reports NaN is as bad as it gets
    return np.clip(out, LOG_MIN, LOG_MAX)


def residual_rgb(r: np.ndarray, hinge: np.ndarray | None = None) -> np.ndarray:
    """uint8 (n, 3) colours; a non-finite residual is drawn as the worst colour."""
    t = (log_residual(r) - LOG_MIN) / (LOG_MAX - LOG_MIN)
    x = t * (len(STOPS) - 1)
    i = np.clip(np.floor(x).astype(int), 0, len(STOPS) - 2)
    w = (x - i)[:, None]
    rgb = STOPS[i] * (1 - w) + STOPS[i + 1] * w
    if hinge is not None:
        zero = np.asarray(hinge, dtype=bool) & (np.asarray(r, dtype=float) == 0.0)
        rgb[zero] = INACTIVE
    return np.round(rgb).astype(np.uint8)


def plotly_colorscale() -> list[list[float | str]]:
    n = len(STOPS) - 1
    return [[i / n, f"rgb({r:.0f},{g:.0f},{b:.0f})"] for i, (r, g, b) in enumerate(STOPS)]


def legend_html(title: str = "whitened residual (log scale)") -> str:
    """A gradient bar with decade ticks, and the swatch for inactive one-sided factors."""
    stops = ", ".join(f"rgb({r:.0f},{g:.0f},{b:.0f})" for r, g, b in STOPS)
    decades = range(int(LOG_MIN), int(LOG_MAX) + 1)
    ticks = "".join(f"<span>1e{d}</span>" for d in decades)
    grey = "rgb({},{},{})".format(*INACTIVE)
    return (
        f'<div style="font-size:0.8em;padding:0 0.5em">'
        f"<div>{title}</div>"
        f'<div style="height:10px;border-radius:3px;background:linear-gradient(to right,{stops})">'
        f"</div>"
        f'<div style="display:flex;justify-content:space-between">{ticks}</div>'
        f'<div><span style="display:inline-block;width:10px;height:10px;background:{grey};'
        f'border-radius:50%"></span> one-sided, inactive (0) &nbsp; '
        f"● state x<sub>k</sub> &nbsp; ◆ control u<sub>k</sub> &nbsp; ✦ hard constraint</div>"
        f"</div>"
    )
