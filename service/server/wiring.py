"""The Zenoh side of one Instance: its queryables' and subscribers' callbacks, workers and token.

Callbacks run on Zenoh's threads and only hand work over (service/server/workers.py); solve
queries take no callback: the instance's worker reads them from Zenoh's channel itself. Every
bad query is answered with `reply_err` carrying an ErrorReply, never a silent drop.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Protocol

from pydantic import BaseModel

from schemas.keys import ALIVE, ERROR, JSON, NEIGHBOURS, PLAN, PROBLEM, SOLVE, SWAP, key
from schemas.load import ProblemError
from schemas.messages import ErrorReply, ObstacleUpdates, ProblemSwap, StateUpdate
from service.errors import InputError
from service.server.codec import (
    decode,
    decode_solve,
    encode,
    encode_reply,
    error_reply,
    plan_json,
)
from service.server.instance import Instance
from service.server.profile import StageProfile
from service.server.workers import ChannelQueue, Mailbox, QueryQueue

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("graphmpc.server")


class Host(Protocol):
    """What a Wiring needs of the service that owns it (service.server.service.Service is one;
    naming it here instead would make the two modules import each other)."""

    session: zenoh.Session | None
    stats: dict[str, int]

    def publish(self, instance: str, suffix: str, msg: BaseModel | bytes) -> None: ...

    def subscribed(self, instance: str, suffix: str) -> bool: ...

    def answer_unknown(self) -> None: ...


def _payload(query: zenoh.Query) -> bytes:
    p = query.payload
    return p.to_bytes() if p is not None else b""


def reply_error(query: zenoh.Query, err: ErrorReply) -> None:
    try:
        query.reply_err(encode(err), encoding=JSON)
    except Exception as e:  # the querier went away or the session is closing
        log.debug("reply_err failed: %s", e)


class Wiring:
    """The Zenoh side of one Instance: its declarations, queue and mailbox."""

    def __init__(self, service: Host, inst: Instance, max_queue: int):
        self.inst = inst
        self.service = service
        # fed by the solve queryable's channel (Service.start attaches it)
        self.solves: ChannelQueue[zenoh.Query] = ChannelQueue(
            f"solve-{inst.name}",
            self._answer_solve,
            max_queue,
            on_busy=self._answer_busy,
            on_drop=self._answer_closing,
            refuse=self._too_large,
        )
        # Problem get/swap get their own worker: a swap compiles for a while, and solves must
        # not queue behind it (only the final pointer swap takes a lock, a short one).
        self.control: QueryQueue[tuple[str, zenoh.Query]] = QueryQueue(
            f"problem-{inst.name}",
            self._answer_problem,
            4,
            on_drop=lambda item: self._answer_closing(item[1]),
        )
        self.states: Mailbox[bytes] = Mailbox(f"state-{inst.name}", self._solve_state)
        self.declared: list[Any] = []
        self.token: Any = None
        self._token_lock = threading.Lock()
        self.withdrawn = False  # the token is down while the instance cannot answer
        self.profile: StageProfile | None = None  # set by the Zenoh bench only
        self._max_payload = inst.limits.max_payload_bytes
        import zenoh  # loaded: the service's session is open

        self._solve_key = zenoh.KeyExpr(key(inst.name, SOLVE))  # each reply's, parsed once

    def watch(self) -> None:
        """Withdraw the alive token while a solve overruns `unresponsive_s`; restore it after.

        "alive" promises an answer; an instance stuck in one solve cannot give one, and a client
        that sees no token can go elsewhere instead of timing out.
        """
        stalled = self.inst.stalled_s()
        limit = self.inst.limits.unresponsive_s
        session = self.service.session
        with self._token_lock:
            if session is None or self.token is None and not self.withdrawn:
                return
            if not self.withdrawn and stalled > limit:
                log.warning(
                    "instance %s: a solve has run %.1f s > unresponsive_s %.1f s: alive withdrawn",
                    self.inst.name,
                    stalled,
                    limit,
                )
                try:
                    self.token.undeclare()
                except Exception as e:
                    log.debug("undeclare token: %s", e)
                self.token, self.withdrawn = None, True
            elif self.withdrawn and stalled <= limit:
                self.token = session.liveliness().declare_token(key(self.inst.name, ALIVE))
                self.withdrawn = False
                log.info("instance %s: answering again: alive declared", self.inst.name)

    # Callbacks on Zenoh's thread: hand over, never raise, never block on a solve.

    def _too_large(self, query: zenoh.Query) -> bool:
        """Answer limit_exceeded at once for a payload over the limit (before any decoding)."""
        try:
            p = query.payload  # its length, without copying it out (the worker does that)
            self.inst.limits.check_payload(0 if p is None else len(p))
            return False
        except InputError as e:
            with query:
                reply_error(query, error_reply(e))
            return True

    def _answer_busy(self, query: zenoh.Query) -> None:
        self.service.stats["busy"] += 1
        with query:
            reply_error(query, ErrorReply(code="busy", message=self._busy_message()))

    def on_problem(self, query: zenoh.Query) -> None:
        self._offer_control(PROBLEM, query)

    def on_swap(self, query: zenoh.Query) -> None:
        self._offer_control(SWAP, query)

    def on_neighbours(self, query: zenoh.Query) -> None:
        # answered here, not queued behind a swap's compile: it copies a few counters under
        # the neighbourhood's lock, as cheap as an obstacle put's validation
        try:
            if self._too_large(query):
                return
            with query:
                if _payload(query).strip():
                    where = key(self.inst.name, NEIGHBOURS)
                    err = InputError("invalid_request", f"a query on {where} only reads", None)
                    reply_error(query, error_reply(err))
                    return
                report = encode(self.inst.neighbour_report())
                query.reply(key(self.inst.name, NEIGHBOURS), report, encoding=JSON)
        except Exception:
            log.exception("neighbours callback")
        finally:
            self.service.answer_unknown()

    def _offer_control(self, kind: str, query: zenoh.Query) -> None:
        try:
            if self._too_large(query):
                return
            if not self.control.offer((kind, query)):
                with query:
                    reply_error(query, ErrorReply(code="busy", message="problem queries queued"))
        except Exception:
            log.exception("problem callback")

    def on_state(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload.to_bytes()
            self.inst.limits.check_payload(len(payload))
            self.states.put(payload)
        except InputError as e:
            self._publish_error(e, "state")
        except Exception:
            log.exception("state callback")

    def on_obstacles(self, sample: zenoh.Sample) -> None:
        # Cheap (validate and store), so done here rather than on a worker.
        try:
            payload = sample.payload.to_bytes()
            self.inst.limits.check_payload(len(payload))
            updates = decode(payload, ObstacleUpdates)
            self.inst.queue_obstacles(updates.obstacles)
        except Exception as e:
            self._publish_error(e, "obstacles")

    def _busy_message(self) -> str:
        return f"instance {self.inst.name}: {self.solves.maxsize} solves already queued"

    # Workers.

    def _answer_solve(self, query: zenoh.Query) -> None:
        try:
            self._solve_query(query)
        finally:
            self.service.answer_unknown()  # this query's wildcard copy among them

    def _solve_query(self, query: zenoh.Query) -> None:
        clock = time.perf_counter
        stamps = [clock()]  # profile.STAGES' boundaries
        with query:
            try:
                payload = query.payload  # its size before any copy or decoding
                if payload is None:
                    payload = b""
                elif len(payload) > self._max_payload:
                    self.inst.limits.check_payload(len(payload))  # limit_exceeded
                else:
                    payload = payload.to_bytes()
                request = decode_solve(payload)
                stamps.append(clock())
                reply = self.inst.solve_external(request)
                stamps.append(clock())
            except Exception as e:
                if not isinstance(e, InputError):
                    log.exception("instance %s: solve failed", self.inst.name)
                self.service.stats["errors"] += 1
                reply_error(query, error_reply(e))
                return
            self.service.stats["solves"] += 1
            detail = request.detail
            body = encode_reply(reply, detail)
            stamps.append(clock())
            try:
                query.reply(self._solve_key, body, encoding=JSON)
            except Exception as e:
                log.debug("reply failed: %s", e)
            stamps.append(clock())
        stamps.append(clock())
        # the query is finalised (the client has its answer): now the dashboard's copy, as a
        # Plan with seq 0 (state puts carry the sender's seq), always at full detail. A full
        # reply's JSON is the Plan's but for its seq; a lower level's Plan is encoded only if
        # someone subscribes (Zenoh would drop it unsent otherwise).
        try:
            if detail == "full":
                self.service.publish(self.inst.name, PLAN, plan_json(body, 0))
            elif self.service.subscribed(self.inst.name, PLAN):
                from service.report import Reporter  # loaded by the solver that answered

                full = Reporter.expand(reply)  # what the client's level left out, built now
                self.service.publish(self.inst.name, PLAN, plan_json(encode_reply(full), 0))
        except Exception as e:  # noqa: BLE001 - a failed publish must not hurt the service
            log.debug("plan publish failed: %s", e)
        if self.profile is not None:
            stamps.append(clock())
            self.profile.record(detail, tuple(stamps), reply.solve_ms)

    def _answer_problem(self, item: tuple[str, zenoh.Query]) -> None:
        try:
            self._problem_query(item)
        finally:
            self.service.answer_unknown()

    def _problem_query(self, item: tuple[str, zenoh.Query]) -> None:
        kind, query = item
        with query:
            try:
                body = _payload(query)
                if kind == SWAP:
                    info = self.inst.swap(decode(body, ProblemSwap).yaml)
                elif body.strip():
                    raise InputError(
                        "invalid_request",
                        f"a query on {key(self.inst.name, PROBLEM)} only reads (no payload); "
                        f"a swap goes to {key(self.inst.name, SWAP)}",
                        None,
                    )
                else:
                    info = self.inst.info()
            except Exception as e:
                if not isinstance(e, InputError | ProblemError):
                    log.exception("instance %s: problem query failed", self.inst.name)
                elif kind == SWAP:
                    log.info("instance %s: swap refused: %s", self.inst.name, e)
                reply_error(query, error_reply(e))
                return
            try:
                query.reply(key(self.inst.name, kind), encode(info), encoding=JSON)
            except Exception as e:
                log.debug("reply failed: %s", e)

    def _answer_closing(self, query: zenoh.Query) -> None:
        with query:
            reply_error(query, ErrorReply(code="busy", message="service shutting down"))

    def _solve_state(self, payload: bytes) -> None:
        try:
            self.inst.check_state_put()
            update = decode(payload, StateUpdate)
            reply = self.inst.solve(update)
        except Exception as e:
            self._publish_error(e, "state")
            return
        # the reply's JSON is its Plan's but for the seq (Instance.plan's, encoded at once)
        self.service.publish(self.inst.name, PLAN, plan_json(encode_reply(reply), update.seq))

    def _publish_error(self, exc: BaseException, what: str) -> None:
        if not isinstance(exc, InputError):
            log.exception("instance %s: %s put failed", self.inst.name, what)
        try:
            self.service.publish(self.inst.name, ERROR, error_reply(exc))
        except Exception as e:
            log.debug("error publish failed: %s", e)

    def close(self) -> None:
        # Only the token is undeclared one by one (clients see the instance go first). The
        # queryables go with the session: in zenoh 1.10 a router keeps routing queries to a
        # wildcard queryable undeclared on its own while another node declares the same key,
        # and every later query waits for its timeout (tests/system/test_router.py guards this).
        with self._token_lock:
            if self.token is not None:
                try:
                    self.token.undeclare()
                except Exception as e:
                    log.debug("undeclare token: %s", e)
            self.token, self.withdrawn = None, False
        self.solves.close()  # queued queries are answered busy while the session is still open
        self.control.close()
        self.states.close()
