"""Where a solve query's time goes inside the service, stage by stage (the Zenoh bench).

A Wiring with a StageProfile set stamps each solve query as it passes from stage to stage;
without one (always, but in `bench.zenoh_roundtrip`) nothing is recorded. The first stamp is
the instance's worker taking the query from Zenoh's channel (no hand-off in Python before it:
workers.ChannelQueue). Stages, in order:

    decode    the payload's size checked, its bytes -> a validated SolveRequest
    solve     Instance.solve_external: the solver's own solve_ms, and around it the locks and
              the SolveReply's construction
    encode    the reply's JSON at the request's detail (codec.encode_reply)
    send      query.reply (its return: the client may have the reply before, the GIL retaken)
    finalise  the query's end (zenoh's final message: a client waiting for it is done)
    plan      the dashboard's Plan put on .../plan, after the reply
"""

from __future__ import annotations

import statistics
import threading

STAGES = ("decode", "solve", "encode", "send", "finalise", "plan")
_SOLVE, _FINALISE = STAGES.index("solve"), STAGES.index("finalise")


class StageProfile:
    """Stamps of solve queries: record() takes perf_counter() at each stage boundary."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.rows: list[tuple[str, tuple[float, ...], float]] = []  # detail, ms per stage, solve_ms

    def record(self, detail: str, stamps: tuple[float, ...], solve_ms: float) -> None:
        ms = tuple((b - a) * 1e3 for a, b in zip(stamps, stamps[1:], strict=False))
        with self._lock:
            self.rows.append((detail, ms, solve_ms))

    def clear(self) -> None:
        with self._lock:
            self.rows.clear()

    def summary(self) -> dict[str, dict[str, dict[str, float]]]:
        """{detail: {stage: {median, p99}}}, ms; `solve` split into solve_ms and its rest,
        and `in_service`: decode to finalise less solve_ms (the service's own share)."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        with self._lock:
            rows = list(self.rows)
        for detail in sorted({r[0] for r in rows}):
            mine = [r for r in rows if r[0] == detail]
            cols: dict[str, list[float]] = {s: [] for s in STAGES}
            cols |= {"solve_ms": [], "solve_rest": [], "in_service": []}
            for _, ms, solve_ms in mine:
                for stage, x in zip(STAGES, ms, strict=False):
                    cols[stage].append(x)
                cols["solve_ms"].append(solve_ms)
                cols["solve_rest"].append(ms[_SOLVE] - solve_ms)
                cols["in_service"].append(sum(ms[: _FINALISE + 1]) - solve_ms)
            out[detail] = {k: _stats(v) for k, v in cols.items() if v}
        return out


def _stats(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)
    return {
        "median": statistics.median(s),
        "p99": s[min(len(s) - 1, round(0.99 * (len(s) - 1)))],
    }
