"""`graphmpc report --quick`: every figure is written at 1200x800 px, is not blank, and report.md
embeds each one with a reading line."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow  # the whole report (~2 min): `make test-all`
FIGURES = (
    "fig5_static_obstacle",
    "fig6_moving_obstacle",
    "fig8_multi_obstacle",
    "fig10_figure_eight",
    "timing",
    "expression_models",
    "fleet_rovers",
)


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    cmd = [sys.executable, "-m", "service.cli", "report", "--quick", "--out", str(out)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    return out


@pytest.mark.parametrize("name", FIGURES)
def test_figure_is_a_real_picture(report: Path, name: str) -> None:
    import matplotlib.image

    path = report / "figures" / f"{name}.png"
    assert path.is_file()
    assert path.stat().st_size < 300_000
    img = matplotlib.image.imread(path)
    assert img.shape[:2] == (800, 1200)
    rgb = img[..., :3].reshape(-1, 3)
    assert float(rgb.std()) > 0.05  # not a blank canvas
    assert len(np.unique((rgb * 255).astype(np.uint8), axis=0)) > 20  # lines, patches, text


def test_report_md_embeds_every_figure_with_a_reading(report: Path) -> None:
    text = (report / "report.md").read_text()
    embedded = re.findall(r"!\[[^\]]*\]\(figures/([\w-]+)\.png\)", text)
    assert sorted(embedded) == sorted(FIGURES)
    assert {p.stem for p in (report / "figures").glob("*.png")} == set(FIGURES)
    for name in FIGURES:
        after = text.split(f"(figures/{name}.png)", 1)[1].strip().splitlines()[0]
        assert re.search(r"\d\.\d", after), f"{name}: no measured number in {after!r}"
    assert "unlike the paper" in text or "as in the paper" in text
