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


# The files whose tests take longest in `make test` (its --durations, fresh clone, Dec 20
# 22:11), heaviest first. pytest-xdist's loadfile hands whole files to whichever worker is free
# in collection order: these go first, so the run does not end with one worker on a long file
# and the other idle (longest-processing-time-first scheduling).
HEAVY_FIRST = [
    "tests/system/test_dashboard_browser.py",
    "tests/system/test_fuzz_service.py",
    "tests/system/test_rust_client.py",
    "tests/system/test_faults.py",
    "tests/system/test_run_any_model.py",
    "tests/system/test_sim_vehicle.py",
    "tests/system/test_failsafe.py",
    "tests/system/test_closed_loop.py",
    "tests/system/test_readme.py",
]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}

    def key(item: pytest.Item) -> int:
        path = Path(str(item.fspath)).resolve()
        try:
            rel = path.relative_to(ROOT).as_posix()
        except ValueError:
            return len(rank)
        return rank.get(rel, len(rank))

    items.sort(key=key)  # stable: each file's own order, and the rest's, are kept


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
