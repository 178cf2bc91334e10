"""Speed levers measured without being built (issue 9), on circle.yaml's linearised graph after
a few ticks: `python -m bench.levers`.

* merged variables: the same linear system re-keyed with p and v of each step as one R^6
  variable (83 -> 62 variables), and with R, p, v as one 9-dimensional variable (41): gtsam's
  elimination time of each, and the step they give (it must be the same);
* iSAM2 against the batch elimination the optimiser does: from scratch (what a relative-time
  horizon would need every tick, every variable moving) and its best case (one prior on x_0
  swapped, nothing relinearised: not a Gauss-Newton iteration, a lower bound);
* the feedback step of a prepared tick (Solver.prepare), for comparison.
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np

from schemas.load import load_problem
from service.solver import Solver


def _median_ms(f, n: int) -> float:
    f()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def _round_robin_ms(fs: list, n: int) -> list[float]:
    """Median ms of each of `fs`, called in turn n times (so all see the same load)."""
    for f in fs:
        f()
    times: list[list[float]] = [[] for _ in fs]
    for _ in range(n):
        for f, ts in zip(fs, times, strict=True):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
    return [1e3 * float(np.median(ts)) for ts in times]


def _merged(solver: Solver, linear: gtsam.GaussianFactorGraph, groups: dict[str, int]):
    """`linear` with the components in `groups` (name -> column offset) of each step stacked
    into one vector variable per step: (graph, its COLAMD ordering, step -> key)."""
    compiled, opt = solver.compiled, solver._optimizer
    width = max(off + compiled.manifolds[c].dim for c, off in groups.items())
    where = {}
    for k, keys in enumerate(compiled.state_keys):
        for c, off in groups.items():
            where[keys[c]] = (k, off)
    new = {k: gtsam.symbol("w", k) for k in range(len(compiled.state_keys))}
    graph, dummy = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for i in range(linear.size()):
        f = linear.at(i)
        A, b = f.jacobian()
        blocks: dict[int, np.ndarray] = {}
        at = 0
        for key in f.keys():
            d = opt._dims[key]
            block = A[:, at : at + d]
            at += d
            if key in where:
                k, off = where[key]
                m = blocks.setdefault(new[k], np.zeros((A.shape[0], width)))
                m[:, off : off + d] += block
            else:
                blocks[key] = block
        terms = list(blocks.items())

        def error(_, values, H, terms=terms, b=b):
            if H is not None:
                for a, (_, m) in enumerate(terms):
                    H[a] = m
            return -b

        unit = gtsam.noiseModel.Unit.Create(A.shape[0])
        graph.add(gtsam.CustomFactor(unit, [t[0] for t in terms], error))
        for key, m in terms:
            if not dummy.exists(key):
                dummy.insert(key, np.zeros(m.shape[1]))
    return graph.linearize(dummy), graph.orderingCOLAMD(), new


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=300)
    args = ap.parse_args()
    problem = load_problem("problems/circle.yaml")
    solver = Solver(problem)
    state = dict(problem.initial_state)
    for i in range(5):
        solver.solve(state, i * problem.horizon.dt)
    opt, compiled = solver._optimizer, solver.compiled
    prog = compiled.program
    values = compiled.values_from([c.copy() for c in prog.columns], prog.controls.copy())
    opt._cost(values)
    linear = opt._linearize(values)
    n = args.repeat
    step = linear.eliminateSequential(opt._ordering).optimize()
    p_key = compiled.state_keys[5]["p"]
    merges = (
        ("p, v as one R6", {"p": 0, "v": 3}),
        ("R, p, v as one 9-vector", {"R": 0, "p": 3, "v": 6}),
    )
    graphs: list[tuple] = [(linear, opt._ordering, 0.0)]
    for _, groups in merges:
        merged, order, new = _merged(solver, linear, groups)
        other = merged.eliminateSequential(order).optimize().at(new[5])
        diff = float(np.abs(other[groups["p"] : groups["p"] + 3] - step.at(p_key)).max())
        graphs.append((merged, order, diff))
    calls = [lambda g=g: g[0].eliminateSequential(g[1]).optimize() for g in graphs]
    base, *rest = _round_robin_ms(calls, n)
    print(f"elimination, {opt._ordering.size()} variables (as the optimiser does): {base:.3f} ms")
    for (label, _), (_, order, diff), ms in zip(merges, graphs[1:], rest, strict=True):
        print(f"elimination, {label}, {order.size()} variables: {ms:.3f} ms ({ms / base:.2f}x; "
              f"same step to {diff:.1e})")  # fmt: skip

    def batch() -> None:
        with compiled.kernel_rows():
            compiled.graph.linearize(values).eliminateSequential(opt._ordering).optimize()

    print(f"batch linearize + eliminate: {_median_ms(batch, n):.3f} ms")

    def isam_from_scratch() -> None:
        with compiled.kernel_rows():
            params = gtsam.ISAM2Params()
            params.relinearizeSkip = 1
            isam = gtsam.ISAM2(params)
            isam.update(compiled.graph, values)
            isam.calculateEstimate()

    ms = _median_ms(isam_from_scratch, n // 3)
    print(f"iSAM2 from scratch (every variable relinearised): {ms:.3f} ms")
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e9)
    params.relinearizeSkip = 10**6
    with compiled.kernel_rows():
        isam = gtsam.ISAM2(params)
        isam.update(compiled.graph, values)
    key = compiled.state_keys[0]["p"]
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)
    last: list[int] = []
    rng = np.random.default_rng(0)

    def swap_prior() -> None:
        g = gtsam.NonlinearFactorGraph()
        target = values.atPoint3(key) + 1e-3 * rng.standard_normal(3)
        g.add(gtsam.PriorFactorPoint3(key, target, noise))
        result = isam.update(g, gtsam.Values(), last[-1:])
        last.append(result.getNewFactorsIndices()[0])
        isam.calculateEstimate()

    ms = _median_ms(swap_prior, n)
    print(f"iSAM2 best case (one prior on x_0 swapped, nothing relinearised): {ms:.3f} ms")

    # the prepared feedback step (Solver.prepare): x_0's root elimination and back-substitution
    solver.prepare(5 * problem.horizon.dt)
    prepared = opt.prepared

    def feedback() -> None:
        opt.prepared = prepared
        opt._feedback()

    ms = _median_ms(feedback, n)
    print(f"prepared feedback step (x_0 prior, root elimination, back-substitution): {ms:.3f} ms")


if __name__ == "__main__":
    main()
