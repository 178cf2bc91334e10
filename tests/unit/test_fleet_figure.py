"""bench/report/fleet.py: the closest pair per tick from a run's summary trace."""

from __future__ import annotations

import numpy as np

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
