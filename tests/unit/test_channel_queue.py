"""ChannelQueue: the solve worker's FIFO, read from a channel with Zenoh's recv/try_recv.

The source here is an in-memory channel with the two calls a Zenoh channel handler offers (a
blocking recv that raises once closed, a try_recv that gives None when empty); the service's
own use of it over Zenoh is tests/system/test_server_lifecycle.py's busy test.
"""

from __future__ import annotations

import queue
import threading

from service.server.workers import ChannelQueue

_CLOSED = object()


class Channel:
    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()

    def put(self, item: object) -> None:
        self._q.put(item)

    def close(self) -> None:
        self._q.put(_CLOSED)

    def recv(self) -> object:
        item = self._q.get()
        if item is _CLOSED:
            raise RuntimeError("channel is empty and closed")
        return item

    def try_recv(self) -> object | None:
        try:
            item = self._q.get_nowait()
        except queue.Empty:
            return None
        if item is _CLOSED:
            self._q.put(_CLOSED)
            raise RuntimeError("channel is empty and closed")
        return item


def _queue(maxsize: int, gate: threading.Event | None = None):
    handled, busy, dropped = [], [], []
    started = threading.Event()

    def handle(item: object) -> None:
        started.set()
        if gate is not None:
            assert gate.wait(5)
        handled.append(item)

    q = ChannelQueue(
        "test",
        handle,
        maxsize,
        on_busy=busy.append,
        on_drop=dropped.append,
        refuse=lambda item: item == "huge",
    )
    return q, handled, busy, dropped, started


def _wait(cond, timeout: float = 5.0) -> bool:
    done = threading.Event()
    for _ in range(int(timeout / 0.01)):
        if cond():
            return True
        done.wait(0.01)
    return cond()


def test_items_are_handled_in_order_and_beyond_the_bound_answered_busy():
    gate = threading.Event()
    q, handled, busy, dropped, started = _queue(2, gate)
    ch = Channel()
    q.attach(ch)
    ch.put(0)
    assert started.wait(5)  # the idle worker took 0 itself and is handling it
    for i in range(1, 6):
        ch.put(i)
    ch.put("huge")
    q.drain()  # the watchdog's look while 0 is in hand: 1, 2 queued, 3-5 busy
    assert busy == [3, 4, 5] and handled == []
    gate.set()
    assert _wait(lambda: handled == [0, 1, 2])
    assert dropped == []
    q.close()
    ch.close()


def test_drain_never_takes_what_an_idle_worker_waits_for():
    q, handled, busy, _, _ = _queue(1)
    ch = Channel()
    q.attach(ch)
    assert _wait(lambda: q._waiting)
    q.drain()
    q.drain()
    for i in range(3):  # each looked for at once: a drain that took it would strand it
        ch.put(i)
        q.drain()
        assert _wait(lambda i=i: handled == list(range(i + 1)), 2.0)
    assert busy == []
    q.close()
    ch.close()


def test_close_answers_what_waits_and_the_worker_drops_what_comes_after():
    gate = threading.Event()
    q, handled, busy, dropped, started = _queue(4, gate)
    ch = Channel()
    q.attach(ch)
    ch.put("a")
    assert started.wait(5)
    ch.put("b")
    q.drain()  # b queued behind a
    ch.put("c")  # still in the channel
    closer = threading.Thread(target=q.close)
    closer.start()  # waits for the item in hand
    assert _wait(lambda: dropped == ["b", "c"])
    gate.set()
    closer.join(5)
    assert not closer.is_alive() and handled == ["a"]
    ch.put("d")  # after the close, before the session's: dropped, not solved
    assert _wait(lambda: dropped == ["b", "c", "d"])
    ch.close()
    assert busy == [] and handled == ["a"]
