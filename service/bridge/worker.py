"""Threads the bridge's asyncio loop leans on: the solve worker (with its deadline), and
MAVSDK's log routing."""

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


class SolveWorker:
    """One daemon thread running solves, so a hung solver can neither block the event loop
    nor keep the process alive at exit."""

    def __init__(self, solve: Callable[[SolveRequest], Solution]):
        self._solve = solve
        self._queue: collections.deque[tuple[SolveRequest, concurrent.futures.Future]] = (
            collections.deque()
        )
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
            sol, solve_s = await asyncio.wait_for(asyncio.shield(waiter), deadline)
        except TimeoutError:
            return late
        except Exception as e:  # noqa: BLE001 - any solver exception is a failed solve
            return Failed(f"solve raised {type(e).__name__}: {e}")
        return Solved(sol, now, solve_s)

    def submit(self, request: SolveRequest) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._cv:
            self._queue.append((request, fut))
            self._cv.notify()
        return fut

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
                request, fut = self._queue.popleft()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                t0 = time.monotonic()
                sol = self._solve(request)
                # The solve's own time (not the loop's wake-up after it): the machine's input.
                fut.set_result((sol, time.monotonic() - t0))
            except BaseException as e:  # noqa: BLE001 - reported as a failed solve
                fut.set_exception(e)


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
