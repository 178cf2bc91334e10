"""Shared by every test: the tests/unit and tests/system split.

`pytest tests/unit` is the fast loop (library code in this process, no sockets); `tests/system`
starts real processes, Zenoh sessions, MAVSDK links and a browser, on 127.0.0.1 only.

Every kernel a test compiles, here or in a process it starts, goes to build/test-kernels (git
ignores build/), never the user's ~/.cache/graphmpc, and is built at -O0 (GRAPHMPC_KERNEL_OPT):
on a cold cache the suite compiles ~100 kernels, and there gcc's time is what counts. -O0
compiles circle.yaml's kernel in a fifth of -O3's time into code ~10x slower (docs/engine.md),
with the same numbers (tests/unit/test_kernels.py); a fresh clone's `make test` took 5 min 34 s
at -O0, 6 min 31 s at -O1 (Dec 20 19:16 and 19:26), every real-time test passing at both.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
# In the repository, not a pytest tmp dir: a fresh clone (CI) compiles each kernel once per run
# and reuses it from then on, and a development checkout stays warm from one run to the next.
KERNEL_CACHE = ROOT / "build" / "test-kernels"


def pytest_configure(config: pytest.Config) -> None:
    # set before any test module is imported, and inherited by every process a test starts
    os.environ["GRAPHMPC_CACHE_DIR"] = str(KERNEL_CACHE)
    os.environ.setdefault("GRAPHMPC_KERNEL_OPT", "-O0")
    # one compiler per build: the suite's workers already fill the cores, and real-time tests
    # beside a build missed deadlines when each build ran one compiler per core (CI, 21:59)
    os.environ.setdefault("GRAPHMPC_KERNEL_JOBS", "1")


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
