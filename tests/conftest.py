"""Shared by every test: the tests/unit and tests/system split.

`pytest tests/unit` is the fast loop (library code in this process, no sockets); `tests/system`
starts real processes, Zenoh sessions, MAVSDK links and a browser, on 127.0.0.1 only.
"""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


@pytest.fixture(scope="session")
def problems_dir() -> Path:
    """The shipped problem files."""
    return PROBLEMS
