"""Threads the bridge's asyncio loop leans on: the solve worker (with its deadline and the
real-time iteration's preparation phase), and MAVSDK's log routing."""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import threading
import time
from collections.abc import Callable

from schemas.messages import Solution, SolveRequest
from service.bridge.machine import Failed, Late, Outcome, Solved

Prepare = Callable[[float], bool]  # Instance.prepare: the next solve's preparation phase
_SAME_T = 1e-9  # the solver's own test for "the prepared time" (Solver.solve)


class SolveWorker:
    """One daemon thread running solves, so a hung solver can neither block the event loop
    nor keep the process alive at exit.

    With `prepare`, the loop asks (`prepare(t)`, once its setpoint is sent) for the next tick's
    solve to be prepared: queued behind the solve, this thread linearises and eliminates its
    first iteration around the predicted state (docs/engine.md) while the loop waits for the
    next tick, so the solve's own time (Solution.solve_ms, the machine's solve_s) stays what it
    took after its state arrived. The preparation's time is counted apart (`prepare_ms`).
    """

    def __init__(self, solve: Callable[[SolveRequest], Solution], prepare: Prepare | None = None):
        self._solve = solve
        self._prepare = prepare
        # a solve (request, its future) or a preparation (None, its time)
        self._queue: collections.deque[
            tuple[SolveRequest, concurrent.futures.Future] | tuple[None, float]
        ] = collections.deque()
        # Written by the worker thread only, read by the loop (plain floats/ints: no lock).
        self._prepared_t: float | None = None  # the time of the last successful preparation
        self.prepares = 0  # preparations that succeeded
        self.prepare_ms = 0.0  # the last preparation's time (successful or not)
        self._cv = threading.Condition()
        self._closed = False
        self._pending: concurrent.futures.Future | None = None
        self._thread = threading.Thread(target=self._run, name="graphmpc-bridge-solve", daemon=True)
        self._thread.start()

    async def within(self, request: SolveRequest, deadline: float, now: float) -> Outcome:
        """Solve `request` (its state measured at `now`) and wait at most `deadline` s.

        Late if the previous solve is still running (another behind it would only be later) or
        this one misses the deadline: its result, when it comes, is for an old state and is
        dropped. An exception is a Failed outcome.
        """
        late = Late(f"solve missed its {deadline * 1000:.0f} ms deadline")
        if self._pending is not None and not self._pending.done():
            return late
        fut = self.submit(request)
        self._pending = fut
        try:
            waiter = asyncio.wrap_future(fut)
            # A late solve's exception is dropped with it; mark it retrieved so asyncio is quiet.
            waiter.add_done_callback(lambda f: f.cancelled() or f.exception())
            sol, solve_s, prepared = await asyncio.wait_for(asyncio.shield(waiter), deadline)
        except TimeoutError:
            return late
        except Exception as e:  # noqa: BLE001 - any solver exception is a failed solve
            return Failed(f"solve raised {type(e).__name__}: {e}")
        return Solved(sol, now, solve_s, prepared)

    def submit(self, request: SolveRequest) -> concurrent.futures.Future:
        """Queue a solve; its future's result is (solution, solve s, whether it was prepared)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._cv:
            self._queue.append((request, fut))
            self._cv.notify()
        return fut

    def prepare(self, t: float | None) -> None:
        """Queue the preparation of the solve at t (None, or no `prepare`: nothing to do)."""
        if t is None or self._prepare is None:
            return
        with self._cv:
            self._queue.append((None, t))
            self._cv.notify()

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                request, job = self._queue.popleft()
            if request is None:
                self._prepare_next(job)  # type: ignore[arg-type]
                continue
            fut: concurrent.futures.Future = job  # type: ignore[assignment]
            if not fut.set_running_or_notify_cancel():
                continue
            # The solver uses a preparation only for a solve at its time without overrides
            # (Solver.solve; anything else discards it): the same test says whether this one is.
            prepared = (
                self._prepared_t is not None
                and abs(request.t - self._prepared_t) <= _SAME_T
                and not request.obstacles
                and request.reference is None
            )
            self._prepared_t = None
            try:
                t0 = time.monotonic()
                sol = self._solve(request)
                # The solve's own time (not the loop's wake-up after it): the machine's input.
                fut.set_result((sol, time.monotonic() - t0, prepared))
            except BaseException as e:  # noqa: BLE001 - reported as a failed solve
                fut.set_exception(e)

    def _prepare_next(self, t: float) -> None:
        """After the tick's setpoint, before the next state: outside every timed call."""
        t0 = time.monotonic()
        try:
            ok = bool(self._prepare(t))  # type: ignore[misc]
        except Exception:  # noqa: BLE001 - the next solve is then a plain one
            logging.getLogger("graphmpc.bridge").exception("bridge: prepare(%.3f) raised", t)
            ok = False
        self.prepare_ms = (time.monotonic() - t0) * 1000.0
        if ok:
            self.prepares += 1
            self._prepared_t = t


_mavsdk_logs_routed = False


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines (coloured, on stderr by default) to the `mavsdk` logger, so
    they obey the application's log level instead of cluttering the status line."""
    global _mavsdk_logs_routed
    if _mavsdk_logs_routed:
        return
    import atexit

    from mavsdk.logging import LogLevel, log_subscribe, log_unsubscribe

    mlog = logging.getLogger("mavsdk")
    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.DEBUG,  # "New system on ..." is noise to an operator
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def handler(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        mlog.log(levels.get(level, logging.INFO), "%s", message)
        return True  # handled: MAVSDK prints nothing itself

    log_subscribe(handler)
    # C threads must not call back into an interpreter that is shutting down.
    atexit.register(log_unsubscribe)
    _mavsdk_logs_routed = True
