"""The dashboard's default view frames the problem (web.framing): in a real headless Chromium,
the obstacles of a 2-D problem 10 m from the origin (problems/boat.yaml) and of circle.yaml
are on screen without touching the camera (a pixel check for their red)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from tests.system.browser_helpers import (
    ROOT,
    body_text,
    canvas_shot,
    chromium_page,
    hide_notifications,
    image_stats,
    need_browser,
    save_screenshot,
    seq_shown,
    three_canvas,
    wait_for,
)
from tests.system.zenoh_helpers import endpoint, free_port, serve

pytestmark = pytest.mark.timeout(240)
MIN_RED_PIXELS = 200  # the two buoys' bodies and shells cover thousands when in view


def red_mask(png: bytes) -> np.ndarray:
    """Pixels of the obstacles' red (web.scene.OBSTACLE, lit and translucent)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 110) & (r > 1.8 * g) & (r > 1.8 * b)


@pytest.mark.slow  # a service, a streamer and a browser page each (~30 s); unit: test_framing.py
@pytest.mark.parametrize(("name", "obstacles"), [("boat", 2), ("circle", 1)])
def test_the_default_view_shows_the_obstacles(name: str, obstacles: int) -> None:
    need_browser()
    from web.app import Dashboard
    from web.loadgen import StateStreamer

    port = free_port()
    with serve(str(ROOT / "problems" / f"{name}.yaml"), "--listen", endpoint(port)):
        streamer = StateStreamer(endpoint(port), name, rate=20.0, seconds=120.0).start()
        dash = Dashboard(connect=endpoint(port), instance=name, port=0).start()
        try:
            with chromium_page() as (page, console):
                page.goto(dash.url)
                wait_for(lambda: f"problem {name}" in body_text(page), 60, "the problem name")
                wait_for(lambda: seq_shown(page), 60, "a plan")
                framed = wait_for(lambda: dash.scene.framed, 30, "the scene framed")
                if name == "boat":
                    assert np.linalg.norm(framed.look_at[:2]) > 8.0  # not the origin
                box = wait_for(lambda: three_canvas(page), 90, "the three.js canvas")
                hide_notifications(page)

                def view() -> bytes:
                    return canvas_shot(page, box)

                def red_view() -> bytes | None:
                    s = view()
                    return s if red_mask(s).sum() >= MIN_RED_PIXELS else None

                wait_for(lambda: image_stats(view())[1] > 50, 60, "a drawn scene")
                shot = wait_for(red_view, 60, "the obstacles' red on screen", every=1.0)
                save_screenshot(page, f"{name}_default_view.png")
                mask = red_mask(shot)
                ys, xs = np.nonzero(mask)
                # Both buoys: their red spans more than one buoy's width on screen.
                if obstacles > 1:
                    assert np.ptp(xs) + np.ptp(ys) > 40, (np.ptp(xs), np.ptp(ys))
                assert console.errors == []
        finally:
            dash.close()
            streamer.close()
