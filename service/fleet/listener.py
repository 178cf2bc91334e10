"""Zenoh adapter of a Neighbourhood (service/fleet/neighbours.py): every plan published under
`graphmpc/@v1/*/plan` and every liveliness token under `graphmpc/@v1/*/alive`, offered to it;
a neighbour's ProblemInfo fetched once (off the callback threads) for how to read its plans.

Which plans reach this session is Zenoh's access control's business: in secure mode only the
instances whose certificate may put on `…/plan` are heard at all (docs/security.md).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from schemas.keys import ALIVE, PLAN, PREFIX, PROBLEM, instance_of, key
from schemas.load import ProblemError, parse_problem
from schemas.messages import ProblemInfo
from service.fleet.neighbours import Neighbourhood, Shape

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("graphmpc.fleet")
QUERY_TIMEOUT_S = 2.0
RETRY_S = 1.0
UNREADABLE_RETRY_S = 30.0  # an instance whose problem has no position: asked again this late


def shape_from_info(payload: bytes) -> Shape:
    """How to read an instance's plans, from its ProblemInfo's JSON (its problem, validated as
    any problem file is: nothing in it is evaluated). ValueError when it has no position."""
    info = ProblemInfo.model_validate_json(payload)
    try:
        problem = parse_problem(info.yaml, source=f"{info.instance}'s problem")
    except ProblemError as e:
        raise ValueError(str(e)) from None
    return Shape.of(problem, info.catalogue_id)


class NeighbourListener:
    """start() subscribes on `session`; close() undeclares. `hood()` gives the Neighbourhood in
    force (a problem swap replaces it; None: the problem has no neighbours any more)."""

    def __init__(self, session: zenoh.Session, hood: Callable[[], Neighbourhood | None]):
        self.session, self.hood = session, hood
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.unreadable: dict[str, str] = {}  # instance -> why its ProblemInfo was not usable
        self._asked: dict[str, float] = {}  # instance -> when its unreadable info was fetched

    def start(self) -> NeighbourListener:
        s = self.session
        self._declared.append(s.declare_subscriber(f"{PREFIX}/*/{PLAN}", self._on_plan))
        self._declared.append(
            s.liveliness().declare_subscriber(f"{PREFIX}/*/{ALIVE}", self._on_alive, history=True)
        )
        self._thread = threading.Thread(target=self._fetch_shapes, name="fleet-info", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        for d in self._declared:
            try:
                d.undeclare()
            except Exception as e:  # noqa: BLE001 - a closed session undeclared it already
                log.debug("undeclare: %s", e)
        self._declared.clear()
        if self._thread is not None:
            self._thread.join(QUERY_TIMEOUT_S + 1.0)
            self._thread = None

    # ------------------------------------------------------------------- callbacks
    def _on_plan(self, sample: zenoh.Sample) -> None:
        try:
            hood = self.hood()
            name = instance_of(str(sample.key_expr), PLAN)
            if hood is None or name is None or not hood.matches(name):
                return
            hood.offer(name, bytes(sample.payload.to_bytes()))
            if name not in self.unreadable and hood.needs_shape():
                self._wake.set()
        except Exception:
            log.exception("neighbour plan callback")

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            import zenoh

            hood = self.hood()
            name = instance_of(str(sample.key_expr), ALIVE)
            if hood is None or name is None:
                return
            hood.alive(name, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            log.exception("neighbour liveliness callback")

    # ------------------------------------------------------------- problem infos
    def _fetch_shapes(self) -> None:
        while not self._stop.is_set():
            hood = self.hood()
            for name in hood.needs_shape() if hood is not None else []:
                if self._stop.is_set():
                    return
                if name in self.unreadable and time.monotonic() - self._asked.get(name, 0.0) < (
                    UNREADABLE_RETRY_S
                ):
                    continue
                self._asked[name] = time.monotonic()
                shape = self._fetch(name)
                if shape is not None:
                    hood.set_shape(name, shape)  # type: ignore[union-attr]
            self._wake.wait(RETRY_S)
            self._wake.clear()

    def _fetch(self, name: str) -> Shape | None:
        try:
            replies = self.session.get(key(name, PROBLEM), timeout=QUERY_TIMEOUT_S)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    shape = shape_from_info(bytes(reply.ok.payload.to_bytes()))
                except ValueError as e:
                    if name not in self.unreadable:
                        log.warning("neighbour %s: its plans cannot be read: %s", name, e)
                    self.unreadable[name] = str(e)
                    return None
                self.unreadable.pop(name, None)
                log.info("neighbour %s: %s (%s), dt %g s", name, shape.component,
                         shape.manifold, shape.dt)  # fmt: skip
                return shape
        except Exception as e:  # noqa: BLE001 - a closed session, a timeout: tried again later
            log.debug("neighbour %s: problem query failed: %s", name, e)
        return None
