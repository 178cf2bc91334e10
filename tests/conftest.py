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


def rover_dict(**parts: object) -> dict:
    """A small SE(2) unicycle (model, state, controls, horizon, x0) as a problem dict, with
    `parts` (reference, factors, obstacles, ...) added: the rover the bench, plant and IPOPT
    baseline tests each complete in their own way. A fresh dict on every call."""
    return {
        "name": "rover",
        "model": {
            "type": "expression",
            "position": "pose",
            "dynamics": {"pose": "[v, 0, w]"},
            "integrator": "rk4",
        },
        "state": {"pose": "SE2"},
        "controls": {
            "v": {"dim": 1, "min": [-1.0], "max": [1.0]},
            "w": {"dim": 1, "min": [-1.5], "max": [1.5]},
        },
        "horizon": {"steps": 15, "dt": 0.1},
        "initial_state": {"pose": [0.0, 0.0, 0.0]},
        **parts,
    }
