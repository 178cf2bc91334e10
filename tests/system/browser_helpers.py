"""Drive Debian's Chromium with Playwright (no browser download) for the dashboard tests.

Only 127.0.0.1 is loaded; the browser is closed, and its processes with it, by the context
manager that launched it.
"""

from __future__ import annotations

import io
import os
import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import pytest

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts"

T = TypeVar("T")


def need_browser() -> None:
    """Skip on a developer machine without Chromium; fail in CI, where a skip would hide a
    missing install step (scripts/install-system.sh installs it)."""
    missing = []
    if not CHROMIUM.exists():
        missing.append(f"{CHROMIUM} (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("playwright (pip install -e '.[dev]')")
    if missing:
        msg = "dashboard browser test needs " + ", ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


class Console:
    """Every console error and uncaught page exception, for the 'no errors' check."""

    def __init__(self, page: Any):
        self.errors: list[str] = []
        page.on("console", self._on_console)
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))

    def _on_console(self, msg: Any) -> None:
        if msg.type == "error":
            self.errors.append(f"console.error: {msg.text}")


@contextmanager
def chromium_page(width: int = 1600, height: int = 1000) -> Iterator[tuple[Any, Console]]:
    """A fresh headless Chromium (Playwright gives it a new temporary profile) and one page."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(30_000)
            yield page, Console(page)
        finally:
            browser.close()


def wait_for(predicate: Callable[[], T], timeout: float, what: str, every: float = 0.25) -> T:
    """Poll until predicate() is truthy; AssertionError naming `what` after timeout seconds."""
    deadline = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = predicate()
        except Exception as e:  # noqa: BLE001 - the page may be mid-render; try again
            last = e
        if last and not isinstance(last, Exception):
            return last
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what} (last: {last!r})")


def body_text(page: Any) -> str:
    return page.inner_text("body")


def seq_shown(page: Any) -> int | None:
    """The plan sequence number in the status panel ("seq 1234")."""
    m = re.search(r"\bseq (\d+)\b", body_text(page))
    return int(m.group(1)) if m else None


def plotly_data(page: Any, index: int) -> str:
    """The data the index-th plotly figure holds, as JSON (plotly keeps it on its div)."""
    return page.evaluate(
        "(i) => { const p = document.querySelectorAll('.js-plotly-plot')[i];"
        " return p && p.data ? JSON.stringify(p.data.map(t => t.z || t.y)) : null; }",
        index,
    )


def uplot_pixels(page: Any, index: int) -> str:
    """A uPlot chart's canvas as a data URL: it changes when the chart redraws new data."""
    return page.evaluate(
        "(i) => { const c = document.querySelectorAll('.uplot canvas')[i];"
        " return c ? c.toDataURL() : null; }",
        index,
    )


def three_canvas(page: Any) -> dict[str, float] | None:
    """The largest canvas on the page (viser's three.js viewport) as its box {x, y, width,
    height}, found in one evaluation: a locator's bounding box is a round trip of its own to a
    renderer busy drawing (~7 s on the 2-core machine)."""
    return page.evaluate(
        "() => { let best = null, area = 0;"
        " for (const c of document.querySelectorAll('canvas')) {"
        " const r = c.getBoundingClientRect(); if (r.width * r.height > area) {"
        " area = r.width * r.height;"
        " best = {x: r.x, y: r.y, width: r.width, height: r.height}; } } return best; }"
    )


def canvas_shot(page: Any, box: dict[str, float]) -> bytes:
    """The page clipped to `box` as PNG: an element screenshot waits for the element to be
    "stable", which a live scene is not (5.4 s a shot against 2.0 s clipped, Dec 21)."""
    return page.screenshot(clip=box, timeout=60_000)


def image_stats(png: bytes) -> tuple[float, int]:
    """(pixel standard deviation, distinct colours) of a PNG: a blank canvas has ~0 and ~1."""
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    # one integer per pixel: np.unique over rows (axis=0) took ~1 s a screenshot
    packed = img.reshape(-1, 3).astype(np.uint32) @ np.array([1 << 16, 1 << 8, 1], np.uint32)
    colours = len(np.unique(packed))
    return float(img.std()), colours


def save_screenshot(page: Any, name: str = "dashboard.png") -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path))
    return path


def hide_notifications(page: Any) -> None:
    """Hide viser's toasts (e.g. 'software WebGL rendering detected', which headless Chromium
    always triggers) so they do not cover the screenshot."""
    page.add_style_tag(content=".mantine-Notifications-notification { display: none !important; }")
