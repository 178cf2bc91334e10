"""bench/report/fleet.py: the closest pair per tick from a run's summary trace."""

from __future__ import annotations

import numpy as np
import pytest

from bench.report.fleet import closest


def test_closest_pair_per_tick_skips_missing_positions() -> None:
    positions = {
        "a": [[0.0, 0.0], [0.0, 0.0], None],
        "b": [[3.0, 4.0], [1.0, 0.0], [5.0, 5.0]],
        "c": [[0.0, 9.0], None, None],
    }
    got = closest(positions)
    assert got[:2].tolist() == [5.0, 1.0]
    assert np.isnan(got[2])  # one position only: no pair


def test_a_fleet_of_processes_is_measured_on_one_grid() -> None:
    """service/fleet/mavlink.measure: each process samples on its own clock; the fleet's
    distances come from its positions interpolated onto one grid of plan time."""
    from schemas.load import load_problem
    from service.fleet.mavlink import measure

    a, b = load_problem("problems/fleet/rover_a.yaml"), load_problem("problems/fleet/rover_b.yaml")
    counts = {"solve_ms": [1.0], "solves": {}, "failsafe_periods": 0, "clipped": 0}
    # a at x = -1 + t, b at x = 1 - t, sampled at other times: they cross at t = 1
    ta = [{"t": t, "p": [-1.0 + t, 0.0]} for t in np.arange(0.0, 2.01, 0.1)]
    tb = [{"t": t, "p": [1.0 - t, 0.5]} for t in np.arange(0.03, 2.04, 0.1)]
    record = measure([a, b], [(ta, counts), (tb, counts)], 10.0)
    assert record.ticks == 20  # from 0.03 (both sampled) to 2.0, every 0.1 s
    # the grid point nearest the crossing: t = 1.03, a at x = 0.03, b at x = -0.03
    assert record.min_distance_m == pytest.approx(np.hypot(0.06, 0.5), abs=1e-9)
    assert record.min_t == pytest.approx(1.03)
    assert record.contacts == 1  # 0.5 m < 0.6 m, one approach
