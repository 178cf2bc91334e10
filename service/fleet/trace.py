"""One vehicle's record in a fleet of processes (`graphmpc run FILE --trace PATH`, what
`graphmpc run A B ... --mavlink` starts per vehicle): its simulator's true position every
control period on the fleet's plan clock, then its counts (solves by status, control periods in
a failsafe, controls clipped, neighbour plans heard), as JSON lines the fleet reads
(service/fleet/mavlink.py)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from schemas.problem import Problem
from service.fleet.run import SolveTally, _timed, neighbour_counts


class Trace:
    def __init__(self, path: str | os.PathLike, problem: Problem) -> None:
        from service.sim.ground import flies_on_the_ground

        self.path = Path(path)
        self.dims = 2 if flies_on_the_ground(problem) else 3
        self.samples: list[dict[str, Any]] = []
        self.tally = SolveTally()
        self.solve_ms: list[float] = []
        self.failsafe_periods = 0
        # (instance, plan t) -> CLOCK_MONOTONIC when this vehicle put the plan: the machine's
        # clock, so a neighbour's process measures its delivery against it (service/fleet/mavlink)
        self.sent: dict[tuple[str, float], float] = {}

    def counting(self, solve: Callable) -> Callable:
        """`solve` counted by status and timed."""
        counted = self.tally.counting(solve)

        def timed(request):  # noqa: ANN001, ANN202 - SolveRequest -> SolveReply
            t0 = time.perf_counter()
            try:
                return counted(request)
            finally:
                self.solve_ms.append((time.perf_counter() - t0) * 1e3)

        return timed

    def publishing(self, publish: Callable, name: str) -> Callable:
        """`publish` that notes when each of this vehicle's plans was put (`sent`)."""
        return _timed(publish, name, self.sent)

    def sample(self, t: float, snapshot: dict, status: Any) -> None:
        p = [float(x) for x in snapshot["p"][: self.dims]]
        self.samples.append({"t": round(t, 6), "p": p})
        if status.state == "failsafe":
            self.failsafe_periods += 1

    def finish(self, snapshot: dict, hood: Any, extra: dict | None = None) -> None:
        """Write the samples and the counts, with `extra` ones (by an atomic rename: a reader
        sees all or none)."""
        rec = None if hood is None else hood.record()  # one copy, taken under its lock
        counts = {
            "solves": self.tally.summary(),
            "solve_ms": self.solve_ms,
            "failsafe_periods": self.failsafe_periods,
            "clipped": int(snapshot.get("clipped", 0)),
            "neighbours": None if rec is None else neighbour_counts(rec),
            "sent": [[name, t, at] for (name, t), at in self.sent.items()],
            "heard": [] if rec is None else [list(e) for e in rec["heard"]],
            "used": [] if rec is None else [list(e) for e in rec["used"]],
            **(extra or {}),
        }
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as f:
            for s in self.samples:
                f.write(json.dumps(s) + "\n")
            f.write(json.dumps({"counts": counts}) + "\n")
        os.replace(tmp, self.path)
