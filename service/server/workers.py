"""The two ways the service takes work off Zenoh's callback thread.

Zenoh delivers every sample and query of a session on its callback thread; a solve done there
would stall every other key, instance and the liveliness traffic behind it. So callbacks only
hand over, and these workers do the work:

- `QueryQueue`: bounded FIFO for queries. Full -> the caller answers `busy` at once; a queued
  MPC request is worth less with every tick it waits, and a client that hears `busy` can back
  off, where one that times out learns nothing.
- `Mailbox`: one slot for streamed states. A newer state overwrites one not yet solved: a
  controller wants the plan for the newest state, never a backlog.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

log = logging.getLogger("graphmpc.server")
T = TypeVar("T")
_STOP = object()


class QueryQueue(Generic[T]):
    """A bounded FIFO on a C-level SimpleQueue: the worker that waits in get() wakes on one
    lock release, where queue.Queue's condition variables made it wake, then wait again for
    the lock the putting callback still held (0.05-0.08 ms per query, bench/zenoh_roundtrip)."""

    def __init__(
        self,
        name: str,
        handle: Callable[[T], None],
        maxsize: int,
        on_drop: Callable[[T], None] | None = None,
    ):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._maxsize = maxsize
        self._waiting = 0  # items put and not yet taken (the bound): under _count
        self._count = threading.Lock()
        self._handle = handle
        self._on_drop = on_drop
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def maxsize(self) -> int:
        return self._maxsize

    def offer(self, item: T) -> bool:
        """Enqueue without blocking; False when full or closed (the caller answers busy)."""
        with self._count:
            if self._closed or self._waiting >= self._maxsize:
                return False
            self._waiting += 1
        self._queue.put(item)
        return True

    def _take(self, block: bool) -> object:
        item = self._queue.get(block)
        if item is not _STOP:
            with self._count:
                self._waiting -= 1
        return item

    def _run(self) -> None:
        while True:
            item = self._take(True)
            if item is _STOP:
                return
            try:
                self._handle(item)
            except Exception:  # the handler answers its own errors; this is a bug guard
                log.exception("%s: handler failed", self._thread.name)

    def close(self, timeout: float = 5.0) -> None:
        """Stop after the item in hand; items still queued go to on_drop (e.g. answer busy)."""
        with self._count:
            self._closed = True
        pending = []
        while True:
            try:
                pending.append(self._take(False))
            except queue.Empty:
                break
        self._queue.put(_STOP)
        for item in pending:
            if item is not _STOP and self._on_drop is not None:
                try:
                    self._on_drop(item)
                except Exception:
                    log.exception("%s: drop failed", self._thread.name)
        self._thread.join(timeout)


class Mailbox(Generic[T]):
    def __init__(self, name: str, handle: Callable[[T], None]):
        self._cond = threading.Condition()
        self._item: T | None = None
        self._closed = False
        self.dropped = 0  # items overwritten before they were handled
        self._handle = handle
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item: T) -> None:
        with self._cond:
            if self._closed:
                return
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._item is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                item, self._item = self._item, None
            try:
                self._handle(item)
            except Exception:
                log.exception("%s: handler failed", self._thread.name)

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout)
