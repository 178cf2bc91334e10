"""The bridge's plan clock: a fixed time grid t_k = k / rate from the start of offboard.

Tick k is scheduled at t0 + t_k (monotonic), its state measured then, and its solve asked for
t_k, so the time the solver plans from is the one the next tick's solve will be asked for
exactly: the next solve can be prepared ahead (real-time iteration, docs/engine.md) when the
grid's period is a whole number of the plan's steps. The plan is indexed from t0 + t_k (the
machine's playback and divergence checks), the time its reference was taken at.

Plain arithmetic (no asyncio, no clock of its own): every input carries its monotonic time.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

_WHOLE = 1e-6  # period / dt within this of an integer: a shift of whole steps


class ClockOrigin:
    """Plan time 0 shared by several bridges (a fleet in one process): the first bridge whose
    clock starts sets it, every later one starts on it. A neighbour's plan is read on its own t
    (service/fleet/neighbours.py), so vehicles that avoid each other need one time base."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.t0: float | None = None

    def claim(self, now: float) -> float:
        with self._lock:
            if self.t0 is None:
                self.t0 = self._shared(now)
            return self.t0

    def _shared(self, now: float) -> float:
        """Time 0 for the first claim, at `now`: its own time, in one process."""
        return now


class FileClockOrigin(ClockOrigin):
    """A ClockOrigin shared by processes on one machine through a file (CLOCK_MONOTONIC, which
    time.monotonic reads on Linux, is the machine's, not the process's): the first claim
    creates the file with its time; a later one reads it. A fleet's `graphmpc run` processes,
    one per vehicle, start their plan clocks on one time 0 this way."""

    WAIT_S = 2.0  # a reader that finds the file before its writer's few bytes are in it

    def __init__(self, path: str | os.PathLike) -> None:
        super().__init__()
        self.path = os.fspath(path)

    def _shared(self, now: float) -> float:
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            pass
        else:
            with os.fdopen(fd, "w") as f:
                f.write(f"{now!r}\n")
            return now
        end = time.monotonic() + self.WAIT_S
        while True:
            with open(self.path) as f:
                text = f.read()
            if text.endswith("\n"):
                t0 = float(text)
                if not math.isfinite(t0):
                    raise ValueError(f"{self.path}: not a time: {text!r}")
                return t0
            if time.monotonic() > end:
                raise ValueError(f"{self.path}: no time written in {self.WAIT_S:g} s")
            time.sleep(0.01)


@dataclass
class PlanClock:
    rate_hz: float
    t0: float | None = None  # monotonic s of plan time 0 (None: not in offboard yet)
    origin: ClockOrigin | None = field(default=None, repr=False)  # a fleet's shared time 0

    def start(self, now: float) -> None:
        self.t0 = now if self.origin is None else self.origin.claim(now)

    def elapsed(self, now: float) -> float:
        """Plan time at `now` (0 before the clock starts): status lines and setpoint records."""
        return 0.0 if self.t0 is None else now - self.t0

    def _k(self, now: float) -> int:
        assert self.t0 is not None
        # nearest grid point: a tick woken a little early or late is still tick k
        return round((now - self.t0) * self.rate_hz)

    def tick(self, now: float) -> tuple[float, float]:
        """A tick running at `now`: its grid time t (0 before the clock starts) and the
        monotonic s of t (`now` before the clock starts), the time its plan is indexed from."""
        if self.t0 is None:
            return 0.0, now
        t = self._k(now) / self.rate_hz
        return t, self.t0 + t

    def next_tick(self, now: float) -> float | None:
        """Monotonic s of the grid tick after the one at `now` (a tick that ran more than half a
        period late has taken the next grid point: the one after it follows, no burst)."""
        if self.t0 is None:
            return None
        return self.t0 + (self._k(now) + 1) / self.rate_hz

    def next_t(self, t: float, dt: float) -> float | None:
        """The grid time after t, if the solve there can be prepared: the warm start's shift
        (period / dt) is a whole number >= 1 of steps and the clock has started; else None."""
        if self.t0 is None or not (dt > 0 and math.isfinite(dt)):
            return None
        steps = 1.0 / (self.rate_hz * dt)
        if round(steps) < 1 or abs(steps - round(steps)) > _WHOLE:
            return None
        return (round(t * self.rate_hz) + 1) / self.rate_hz


def tick_rate(times: Sequence[float]) -> float:
    """Ticks per second over the recent tick times (0 until there are three)."""
    n = len(times)
    return (n - 1) / (times[-1] - times[0]) if n > 2 and times[-1] > times[0] else 0.0
