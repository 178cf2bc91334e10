"""The graphmpc Zenoh service: queryables, subscribers and publishers for solver instances.

Key expressions (all payloads JSON, encoding application/json; docs/zenoh.md has the details):

    graphmpc/@v1/<instance>/solve      queryable   SolveRequest -> SolveReply
    graphmpc/@v1/<instance>/state      subscriber  StateUpdate; each one solved, newest wins
    graphmpc/@v1/<instance>/plan       publisher   Plan: every solve, of a StateUpdate (its seq)
                                                   or of a solve query (seq 0, after the reply)
    graphmpc/@v1/<instance>/obstacles  subscriber  ObstacleUpdates, applied at the next solve
    graphmpc/@v1/<instance>/problem    queryable   empty -> ProblemInfo; ProblemSwap -> swap
    graphmpc/@v1/<instance>/error      publisher   ErrorReply for a bad put on state/obstacles
    graphmpc/@v1/<instance>/alive      liveliness  token held while the instance serves

Every bad query is answered with `reply_err` carrying an ErrorReply; no handler lets an
exception escape (Zenoh would drop the query silently and the client would only see a timeout).

In-process API (used by `graphmpc serve`, `graphmpc run` and the dashboard tests):

    from service.server import Service
    with Service([("circle", problem, yaml_text)], listen=["tcp/127.0.0.1:7447"]) as svc:
        inst = svc.instances["circle"]
        reply = inst.solve(SolveRequest(state=..., t=0.0))   # same lock as Zenoh solves
        inst.publish("status", status_msg)                   # -> graphmpc/@v1/circle/status
        inst.problem                                         # the Problem in force
        svc.wait()                                           # until SIGINT/SIGTERM (main thread)

`Service(...)` compiles every problem (gtsam) at construction; `start()` opens the Zenoh session
and declares everything, the liveliness token last, so "alive" means "answers queries";
`close()` undeclares the token first, answers queued queries `busy`, and closes the session.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from schemas.keys import (
    ALIVE,
    ERROR,
    JSON,
    OBSTACLES,
    PLAN,
    PREFIX,
    PROBLEM,
    SOLVE,
    STATE,
    instance_of,
    key,
    valid_instance_name,
)
from schemas.load import ProblemError
from schemas.messages import (
    ErrorReply,
    ObstacleUpdates,
    Plan,
    ProblemSwap,
    SolveRequest,
    StateUpdate,
)
from schemas.problem import Problem
from schemas.session import DEFAULT_ENDPOINT, Mode, open_session, zenoh_config
from service.errors import InputError
from service.server.codec import decode, encode, error_reply
from service.server.instance import Instance, reply_from
from service.server.workers import Mailbox, QueryQueue

if TYPE_CHECKING:
    import zenoh

__all__ = ["Instance", "Service", "DEFAULT_QUEUE"]

log = logging.getLogger("graphmpc.server")
DEFAULT_QUEUE = 16  # solve queries waiting per instance before `busy`; see docs/zenoh.md


def _payload(query: zenoh.Query) -> bytes:
    p = query.payload
    return p.to_bytes() if p is not None else b""


def _reply_error(query: zenoh.Query, err: ErrorReply) -> None:
    try:
        query.reply_err(encode(err), encoding=JSON)
    except Exception as e:  # the querier went away or the session is closing
        log.debug("reply_err failed: %s", e)


class _Wiring:
    """The Zenoh side of one Instance: its declarations, queue and mailbox."""

    def __init__(self, service: Service, inst: Instance, max_queue: int):
        self.inst = inst
        self.service = service
        self.solves: QueryQueue[zenoh.Query] = QueryQueue(
            f"solve-{inst.name}", self._answer_solve, max_queue, on_drop=self._answer_closing
        )
        # Problem get/swap get their own worker: a swap compiles for a while, and solves must
        # not queue behind it (only the final pointer swap takes the solve lock).
        self.control: QueryQueue[zenoh.Query] = QueryQueue(
            f"problem-{inst.name}", self._answer_problem, 4, on_drop=self._answer_closing
        )
        self.states: Mailbox[bytes] = Mailbox(f"state-{inst.name}", self._solve_state)
        self.declared: list[Any] = []
        self.token: Any = None

    # Callbacks on Zenoh's thread: hand over, never raise, never block on a solve.

    def on_solve(self, query: zenoh.Query) -> None:
        try:
            if not self.solves.offer(query):
                self.service.stats["busy"] += 1
                with query:
                    _reply_error(query, ErrorReply(code="busy", message=self._busy_message()))
        except Exception:
            log.exception("solve callback")

    def on_problem(self, query: zenoh.Query) -> None:
        try:
            if not self.control.offer(query):
                with query:
                    _reply_error(query, ErrorReply(code="busy", message="problem queries queued"))
        except Exception:
            log.exception("problem callback")

    def on_state(self, sample: zenoh.Sample) -> None:
        try:
            self.states.put(sample.payload.to_bytes())
        except Exception:
            log.exception("state callback")

    def on_obstacles(self, sample: zenoh.Sample) -> None:
        # Cheap (validate and store), so done here rather than on a worker.
        try:
            updates = decode(sample.payload.to_bytes(), ObstacleUpdates)
            self.inst.queue_obstacles(updates.obstacles)
        except Exception as e:
            self._publish_error(e, "obstacles")

    def _busy_message(self) -> str:
        return f"instance {self.inst.name}: {self.solves.maxsize} solves already queued"

    # Workers.

    def _answer_solve(self, query: zenoh.Query) -> None:
        with query:
            try:
                request = decode(_payload(query), SolveRequest)
                reply = self.inst.solve(request)
            except Exception as e:
                if not isinstance(e, InputError):
                    log.exception("instance %s: solve failed", self.inst.name)
                self.service.stats["errors"] += 1
                _reply_error(query, error_reply(e))
                return
            self.service.stats["solves"] += 1
            try:
                query.reply(key(self.inst.name, SOLVE), encode(reply), encoding=JSON)
            except Exception as e:
                log.debug("reply failed: %s", e)
        # the query is finalised (the client has its answer): now the dashboard's copy, as a
        # Plan with seq 0 (state puts carry the sender's seq)
        try:
            self.service.publish(self.inst.name, PLAN, reply_from(reply, self.inst.name, cls=Plan))
        except Exception as e:  # noqa: BLE001 - a failed publish must not hurt the service
            log.debug("plan publish failed: %s", e)

    def _answer_problem(self, query: zenoh.Query) -> None:
        with query:
            try:
                body = _payload(query)
                if body.strip():
                    info = self.inst.swap(decode(body, ProblemSwap).yaml)
                else:
                    info = self.inst.info()
            except Exception as e:
                if not isinstance(e, InputError | ProblemError):
                    log.exception("instance %s: problem query failed", self.inst.name)
                _reply_error(query, error_reply(e))
                return
            try:
                query.reply(key(self.inst.name, PROBLEM), encode(info), encoding=JSON)
            except Exception as e:
                log.debug("reply failed: %s", e)

    def _answer_closing(self, query: zenoh.Query) -> None:
        with query:
            _reply_error(query, ErrorReply(code="busy", message="service shutting down"))

    def _solve_state(self, payload: bytes) -> None:
        try:
            update = decode(payload, StateUpdate)
            reply = self.inst.solve(update)
        except Exception as e:
            self._publish_error(e, "state")
            return
        plan = reply_from(reply, self.inst.name, cls=Plan, seq=update.seq)
        self.service.publish(self.inst.name, PLAN, plan)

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
        if self.token is not None:
            try:
                self.token.undeclare()
            except Exception as e:
                log.debug("undeclare token: %s", e)
        self.solves.close()  # queued queries are answered busy while the session is still open
        self.control.close()
        self.states.close()


class Service:
    """Serve instances over one Zenoh session. See the module docstring."""

    def __init__(
        self,
        problems: Sequence[tuple[str, Problem, str]],
        *,
        listen: Sequence[str] | None = (DEFAULT_ENDPOINT,),
        connect: Sequence[str] = (),
        mode: Mode = "peer",
        config_path: str | Path | None = None,
        max_queue: int = DEFAULT_QUEUE,
    ):
        if not problems:
            raise ValueError("Service needs at least one problem")
        names = [name for name, _, _ in problems]
        for name in names:
            if not valid_instance_name(name):
                raise ValueError(f"instance name {name!r}: use letters, digits, _ - .")
        if len(set(names)) != len(names):
            raise ValueError(f"instance names must be unique: {names}")
        if mode == "router":
            # A router works, but users expect `graphmpc router` for that; peer/client is the
            # normal case for a service.
            log.info("service running in router mode")
        self._config = zenoh_config(
            mode=mode, listen=listen, connect=connect, config_path=config_path
        )
        self._max_queue = max_queue
        self.instances: dict[str, Instance] = {
            name: Instance(name, problem, text) for name, problem, text in problems
        }
        self.stats = {"solves": 0, "errors": 0, "busy": 0}  # approximate (unlocked counters)
        self.session: zenoh.Session | None = None
        self._wirings: dict[str, _Wiring] = {}
        self._global: list[Any] = []
        self._alive: set[str] = set()
        self._publishers: dict[str, Any] = {}
        self._pub_lock = threading.Lock()
        self._stop = threading.Event()

    # ---------------------------------------------------------------------------- lifecycle

    def start(self) -> Service:
        if self.session is not None:
            return self
        self.session = open_session(self._config)
        s = self.session
        try:
            # Whom else is alive on the network: a query for an instance nobody serves gets an
            # unknown_instance error from every service, one served elsewhere gets none from us.
            self._global.append(
                s.liveliness().declare_subscriber(
                    f"{PREFIX}/*/{ALIVE}", self._on_alive, history=True
                )
            )
            for suffix in (SOLVE, PROBLEM):
                self._global.append(s.declare_queryable(f"{PREFIX}/*/{suffix}", self._on_unknown))
            for name, inst in self.instances.items():
                w = _Wiring(self, inst, self._max_queue)
                self._wirings[name] = w
                inst._publish = lambda suffix, msg, _n=name: self.publish(_n, suffix, msg)
                w.declared += [
                    s.declare_queryable(key(name, SOLVE), w.on_solve),
                    s.declare_queryable(key(name, PROBLEM), w.on_problem),
                    s.declare_subscriber(key(name, STATE), w.on_state),
                    s.declare_subscriber(key(name, OBSTACLES), w.on_obstacles),
                ]
                w.token = s.liveliness().declare_token(key(name, ALIVE))
        except BaseException:
            self.close()
            raise
        log.info("serving %s", ", ".join(self.instances))
        return self

    def close(self) -> None:
        for w in self._wirings.values():
            w.close()
        self._wirings.clear()
        self._global.clear()  # undeclared by session.close(); see _Wiring.close
        for inst in self.instances.values():
            inst._publish = None
        with self._pub_lock:
            self._publishers.clear()
        if self.session is not None:
            try:
                self.session.close()
            except Exception as e:
                log.debug("session close: %s", e)
            self.session = None

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stop(self) -> None:
        """Make `wait()` return (thread-safe; also what SIGINT/SIGTERM do)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> None:
        """Block until stop(), SIGINT or SIGTERM (handlers installed only on the main thread)."""
        restore: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():

            def handler(signum: int, frame: FrameType | None) -> None:
                self._stop.set()

            for sig in (signal.SIGINT, signal.SIGTERM):
                restore[sig] = signal.signal(sig, handler)
        try:
            # Short waits so a signal handler runs promptly on the main thread.
            waited = 0.0
            while not self._stop.wait(0.2):
                waited += 0.2
                if timeout is not None and waited >= timeout:
                    break
        finally:
            for sig, old in restore.items():
                signal.signal(sig, old)

    # ------------------------------------------------------------------------------ publish

    def publish(self, instance: str, suffix: str, msg: BaseModel) -> None:
        """Put msg JSON on graphmpc/@v1/<instance>/<suffix> (publishers declared once)."""
        k = key(instance, suffix)
        pub = self._publishers.get(k)
        if pub is None:
            with self._pub_lock:
                if self.session is None:
                    raise RuntimeError("the service is not started")
                pub = self._publishers.get(k)
                if pub is None:
                    pub = self.session.declare_publisher(k, encoding=JSON)
                    self._publishers[k] = pub
        pub.put(encode(msg))

    def publisher(self, instance: str) -> Callable[[str, BaseModel], None]:
        """publish(suffix, msg) bound to one instance, as the MAVSDK bridge takes it."""
        return lambda suffix, msg: self.publish(instance, suffix, msg)

    # ----------------------------------------------------------------- network-wide callbacks

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            import zenoh

            name = instance_of(str(sample.key_expr), ALIVE)
            if name is None:
                return
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)
        except Exception:
            log.exception("liveliness callback")

    def _on_unknown(self, query: zenoh.Query) -> None:
        # Matches every instance's solve/problem key, ours included; only a concrete name that
        # nobody on the network holds an alive token for gets an answer.
        try:
            with query:
                name = instance_of(str(query.key_expr))
                if name is None or name in self.instances or name in self._alive:
                    return
                known = ", ".join(sorted(self._alive)) or "none"
                _reply_error(
                    query,
                    ErrorReply(
                        code="unknown_instance",
                        message=f"no instance {name!r} is alive (alive: {known})",
                        path=None,
                    ),
                )
        except Exception:
            log.exception("unknown-instance callback")
