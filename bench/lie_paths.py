"""The groups' generated numeric paths (service/manifolds/generated.py) against gtsam's own
⊞/⊟ in the same process, on the same numpy points (gtsam's with the conversion to and from its
value, as the removed numeric paths called it; `_raw` without): µs per call, best of 3 runs.

    python -m bench.lie_paths [--calls 20000]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from service.manifolds import manifold


def best_us(fn: Callable[[], object], calls: int) -> float:
    """The best of three runs of `calls` calls, µs per call."""
    fn()
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    out = {}
    for name in ("SO3", "SE2", "SE3"):
        m = manifold(name)
        x, y = (m.retract(m.identity(), rng.normal(size=m.dim)) for _ in range(2))
        d = 0.1 * rng.normal(size=m.dim)
        gx, gy = m.gtsam.value(x), m.gtsam.value(y)
        g = m.gtsam
        cols = np.column_stack([m.to_data(m.retract(x, 0.1 * rng.normal(size=m.dim)))] * 21)
        out[name] = {
            "retract_us": round(best_us(lambda m=m, x=x, d=d: m.retract(x, d), args.calls), 2),
            "gtsam_retract_us": round(
                best_us(lambda x=x, d=d, g=g: g.point(g.value(x).retract(d)), args.calls), 2
            ),
            "gtsam_retract_raw_us": round(best_us(lambda a=gx, d=d: a.retract(d), args.calls), 2),
            "local_us": round(best_us(lambda m=m, x=x, y=y: m.local(x, y), args.calls), 2),
            "gtsam_local_us": round(
                best_us(lambda x=x, y=y, g=g: g.value(x).localCoordinates(g.value(y)), args.calls),
                2,
            ),
            "gtsam_local_raw_us": round(
                best_us(lambda a=gx, b=gy: a.localCoordinates(b), args.calls), 2
            ),
            "log_21_columns_us": round(
                best_us(lambda m=m, c=cols: m.coordinates(c), args.calls // 4), 2
            ),
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
