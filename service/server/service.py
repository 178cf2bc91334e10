"""The graphmpc Zenoh service: queryables, subscribers and publishers for solver instances.

Key expressions (all payloads JSON, encoding application/json; docs/zenoh.md has the details):

    graphmpc/@v1/<instance>/solve      queryable   SolveRequest -> SolveReply
    graphmpc/@v1/<instance>/state      subscriber  StateUpdate; each one solved, newest wins
    graphmpc/@v1/<instance>/plan       publisher   Plan: every solve, of a StateUpdate (its seq)
                                                   or of a solve query (seq 0, after the reply)
    graphmpc/@v1/<instance>/obstacles  subscriber  ObstacleUpdates, applied at the next solve
    graphmpc/@v1/<instance>/problem    queryable   empty -> ProblemInfo (it only reads)
    graphmpc/@v1/<instance>/problem/swap queryable ProblemSwap -> the new ProblemInfo
    graphmpc/@v1/<instance>/neighbours queryable   empty -> NeighbourReport (docs/fleet.md)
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
A query for an instance nobody serves is answered `unknown_instance` from a ring the wildcard
queryables fill, after the next answer of any worker or within 0.1 s (the watchdog).
While one of an instance's solves runs longer than `Limits.unresponsive_s` its token is withdrawn
(a watchdog thread), and declared again when the solve returns.

`secure=DIR` opens the session with mutual TLS and the role ACL (schemas/session.py); `limits`
bounds what one request may cost (service/server/limits.py, docs/security.md).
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
    JSON,
    NEIGHBOURS,
    OBSTACLES,
    PREFIX,
    PROBLEM,
    SOLVE,
    STATE,
    SWAP,
    instance_of,
    key,
    valid_instance_name,
)
from schemas.messages import ErrorReply
from schemas.problem import Problem
from schemas.session import DEFAULT_ENDPOINT, Mode, open_session, zenoh_config
from service.server.codec import encode
from service.server.instance import Instance
from service.server.limits import Limits
from service.server.wiring import Wiring, reply_error

if TYPE_CHECKING:
    import zenoh

__all__ = ["Instance", "Service", "DEFAULT_QUEUE"]

log = logging.getLogger("graphmpc.server")
DEFAULT_QUEUE = 16  # solve queries waiting per instance before `busy`; see docs/zenoh.md
# wildcard queries held between answer_unknown calls; a flood beyond it drops the oldest (each
# finalised unanswered: its client times out instead of hearing unknown_instance)
UNKNOWN_RING = 1024
# solve queries held in Zenoh's channel until the instance's worker (after each answer) or the
# watchdog (every 0.1 s) queues them or answers them busy; a flood beyond it drops the oldest
SOLVE_CHANNEL = 1024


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
        secure: str | Path | None = None,
        limits: Limits | None = None,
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
            mode=mode, listen=listen, connect=connect, config_path=config_path, secure=secure
        )
        self.secure = secure
        self.limits = limits or Limits()
        self._max_queue = max_queue
        self.instances: dict[str, Instance] = {
            name: Instance(name, problem, text, self.limits) for name, problem, text in problems
        }
        self.stats = {"solves": 0, "errors": 0, "busy": 0}  # approximate (unlocked counters)
        self.session: zenoh.Session | None = None
        self._wirings: dict[str, Wiring] = {}
        self._global: list[Any] = []
        self._alive: set[str] = set()
        self._publishers: dict[str, Any] = {}
        self._pub_lock = threading.Lock()
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._closing = threading.Event()
        self._unknown: list[Any] = []  # the wildcard queryables' rings (answer_unknown)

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
            import zenoh

            for name, inst in self.instances.items():
                w = Wiring(self, inst, self._max_queue)
                self._wirings[name] = w
                inst._publish = lambda suffix, msg, _n=name: self.publish(_n, suffix, msg)
                solve = s.declare_queryable(
                    key(name, SOLVE), zenoh.handlers.RingChannel(SOLVE_CHANNEL)
                )
                w.solves.attach(solve)
                w.declared += [
                    solve,
                    s.declare_queryable(key(name, PROBLEM), w.on_problem),
                    s.declare_queryable(key(name, SWAP), w.on_swap),
                    s.declare_queryable(key(name, NEIGHBOURS), w.on_neighbours),
                    s.declare_subscriber(key(name, STATE), w.on_state),
                    s.declare_subscriber(key(name, OBSTACLES), w.on_obstacles),
                ]
            # The wildcard queryables match our own instances' keys too: a Python callback per
            # query took the GIL just as the instance's worker woke for its solve (a second
            # wake-up on the reply path, 0.06-0.15 ms measured). Into a ring instead, with no
            # Python on Zenoh's thread, answered by answer_unknown (module docstring).
            for suffix in (SOLVE, PROBLEM, SWAP, NEIGHBOURS):
                ring = zenoh.handlers.RingChannel(UNKNOWN_RING)
                q = s.declare_queryable(f"{PREFIX}/*/{suffix}", ring)
                self._global.append(q)
                self._unknown.append(q)
            for name, w in self._wirings.items():
                w.token = s.liveliness().declare_token(key(name, ALIVE))
                # if its problem has neighbours (now or after a swap)
                self.instances[name].listen_neighbours(s)
        except BaseException:
            self.close()
            raise
        self._closing.clear()
        self._watchdog = threading.Thread(target=self._watch, name="alive-watchdog", daemon=True)
        self._watchdog.start()
        how = f"mutual TLS + role ACL from {self.secure}" if self.secure else "no authentication"
        log.info("serving %s (%s)", ", ".join(self.instances), how)
        return self

    def _watch(self) -> None:
        while not self._closing.wait(0.1):
            for w in list(self._wirings.values()):
                try:
                    w.solves.drain()  # busy for those beyond the queue, while a solve runs
                    w.watch()
                except Exception:
                    log.exception("alive watchdog")
            self.answer_unknown()

    def answer_unknown(self) -> None:
        """Answer every query the wildcard queryables hold: unknown_instance for a name nobody
        serves, nothing (the query dropped) for the rest. The workers call this after each
        answer (their own query's wildcard copy is there by then: Zenoh finalises a query once
        every queryable has dropped it), the watchdog every 0.1 s."""
        for ring in list(self._unknown):
            while True:
                try:
                    query = ring.try_recv()
                except Exception:  # undeclared: the service is closing
                    break
                if query is None:
                    break
                self._on_unknown(query)

    def close(self) -> None:
        self._closing.set()
        if self._watchdog is not None:
            self._watchdog.join(2.0)
            self._watchdog = None
        for inst in self.instances.values():
            inst.stop_neighbours()
        wirings = list(self._wirings.values())
        for w in wirings:
            w.close()
        self._wirings.clear()
        self._unknown = []
        self._global.clear()  # undeclared by session.close(); see Wiring.close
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
        for w in wirings:
            # the solve worker's recv ends with the session; it must be gone before the
            # interpreter is (a daemon thread woken in Rust during finalisation aborts it)
            w.solves.join(2.0)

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

    def publish(self, instance: str, suffix: str, msg: BaseModel | bytes) -> None:
        """Put msg JSON (or JSON bytes already encoded) on graphmpc/@v1/<instance>/<suffix>."""
        self._publisher(key(instance, suffix)).put(msg if isinstance(msg, bytes) else encode(msg))

    def subscribed(self, instance: str, suffix: str) -> bool:
        """Whether a subscriber anywhere matches graphmpc/@v1/<instance>/<suffix> now (a put
        without one goes nowhere: what it would cost to encode can be saved)."""
        return bool(self._publisher(key(instance, suffix)).matching_status.matching)

    def _publisher(self, k: str) -> Any:
        """The publisher of key k, declared once."""
        pub = self._publishers.get(k)
        if pub is None:
            with self._pub_lock:
                if self.session is None:
                    raise RuntimeError("the service is not started")
                pub = self._publishers.get(k)
                if pub is None:
                    pub = self.session.declare_publisher(k, encoding=JSON)
                    self._publishers[k] = pub
        return pub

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
                reply_error(
                    query,
                    ErrorReply(
                        code="unknown_instance",
                        message=f"no instance {name!r} is alive (alive: {known})",
                        path=None,
                    ),
                )
        except Exception:
            log.exception("unknown-instance callback")
