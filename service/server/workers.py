"""The ways the service takes work off Zenoh's callback threads.

zenoh-python runs each Python callback on a thread of its own, fed by Zenoh; a solve done there
would stall every later query of that key, and a long one all of them. So callbacks only hand
over, and these workers do the work:

- `ChannelQueue`: the solve queries' bounded FIFO, read by its worker from the queryable's Zenoh
  channel (no callback thread to wake first). A query beyond the bound is answered `busy` when
  the worker next looks (after each solve) or the watchdog does (every 0.1 s); a queued MPC
  request is worth less with every tick it waits, and a client that hears `busy` can back off,
  where one that times out learns nothing.
- `QueryQueue`: bounded FIFO for the other queries (problem, swap). Full -> the caller answers
  `busy` at once.
- `Mailbox`: one slot for streamed states. A newer state overwrites one not yet solved: a
  controller wants the plan for the newest state, never a backlog.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import deque
from collections.abc import Callable
from typing import Any, Generic, TypeVar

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


class ChannelQueue(Generic[T]):
    """A bounded FIFO fed straight by a Zenoh channel handler: no Python on Zenoh's side.

    A Python callback on a queryable runs on a thread zenoh-python starts for it, so a hand-off
    from it to a worker woke two threads one after the other; here the worker waits in the
    channel's recv (GIL released) and is the only one woken (two instances of one service, one
    each way, interleaved: the first-control round trip 0.03-0.08 ms shorter this way). What
    a callback did at once is done when the worker next looks, after each item and at every
    `drain()` (the service's watchdog, 0.1 s): a query `refuse` answers (its payload too large)
    is not queued, those beyond `maxsize` waiting are answered by `on_busy`, the rest keep
    their order. `source` is the declared queryable (its recv and try_recv), attached once
    declared.
    """

    def __init__(
        self,
        name: str,
        handle: Callable[[T], None],
        maxsize: int,
        on_busy: Callable[[T], None],
        on_drop: Callable[[T], None],
        refuse: Callable[[T], bool] = lambda item: False,
    ):
        self._name = name
        self._handle, self._on_busy, self._on_drop = handle, on_busy, on_drop
        self._refuse = refuse
        self._maxsize = maxsize
        self._pending: deque[T] = deque()
        self._lock = threading.Lock()  # _pending, _waiting and the source's try_recv
        self._waiting = False  # the worker is in recv: drain() must not take what it waits for
        self._handling = threading.Lock()  # held while the worker has an item in hand
        self._closed = False
        self._source: Any = None
        self._thread: threading.Thread | None = None

    @property
    def maxsize(self) -> int:
        return self._maxsize

    def attach(self, source: Any) -> None:
        self._source = source
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def drain(self) -> None:
        """Queue what the channel holds, answering busy beyond maxsize (while the worker is
        busy: an idle one takes the next query itself)."""
        with self._lock:
            if not self._waiting:
                self._drain()

    def _drain(self) -> None:  # under _lock
        while True:
            try:
                item = self._source.try_recv()
            except Exception:  # the session closed
                return
            if item is None:
                return
            if self._closed:
                self._drop(item)
                continue
            try:
                if self._refuse(item):
                    continue
                if len(self._pending) >= self._maxsize:
                    self._on_busy(item)
                    continue
            except Exception:
                log.exception("%s: busy reply failed", self._name)
                continue
            self._pending.append(item)

    def _drop(self, item: T) -> None:
        try:
            self._on_drop(item)
        except Exception:
            log.exception("%s: drop failed", self._name)

    def _run(self) -> None:
        while True:
            with self._lock:
                self._drain()
                item = self._pending.popleft() if self._pending else None
                self._waiting = item is None
            if item is None:
                try:
                    item = self._source.recv()
                except Exception:  # the session closed: no more queries
                    return
                with self._lock:
                    self._waiting = False
            with self._handling:
                if self._closed:
                    self._drop(item)
                    continue
                try:
                    self._handle(item)
                except Exception:  # the handler answers its own errors; this is a bug guard
                    log.exception("%s: handler failed", self._name)

    def close(self, timeout: float = 5.0) -> None:
        """Answer everything waiting with on_drop; the worker finishes the item in hand and
        drops any later one until the session's close ends its recv."""
        with self._lock:
            self._closed = True
            pending, self._pending = list(self._pending), deque()
        for item in pending:
            self._drop(item)
        if self._source is not None:
            with self._lock:
                self._drain()  # what is still in the channel, in its order
        if self._handling.acquire(timeout=timeout):  # the item in hand is answered
            self._handling.release()

    def join(self, timeout: float) -> None:
        """Wait for the worker to end (once the source's recv raises: its session closed)."""
        if self._thread is not None:
            self._thread.join(timeout)
