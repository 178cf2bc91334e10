"""Python client of the graphmpc Zenoh API (docs/zenoh.md).

    from clients import Client, GraphmpcError

    with Client("tcp/127.0.0.1:7447") as c:
        print(c.instances())                                   # ['circle', ...]
        reply = c.solve("circle", {"R": [1, 0, 0, 0], "p": [2, 0, 1], "v": [0, 1.5, 0]}, t=0.0)
        print(reply.status, reply.controls[0])
        fast = c.solve("circle", x0, t=0.05, detail="first_control")  # controls == [u_0] only
        sub = c.subscribe_plan("circle", lambda plan: print(plan.seq, plan.status))
        stream = c.stream_state("circle")
        stream.send({"R": [1, 0, 0, 0], "p": [2, 0, 1], "v": [0, 1.5, 0]}, t=0.05)
        c.set_obstacles("circle", [{"name": "ball", "position": [0, 2, 1]}])
        c.swap_problem("circle", open("problems/circle.yaml").read())
    # GraphmpcError(.code, .message, .path) carries the service's ErrorReply;
    # UnknownInstanceError ("nobody serves it") and ReplyTimeoutError ("alive, no answer")
    # are its subclasses.

    # A service started with --secure DIR (docs/security.md): mutual TLS, and a role
    with Client("tls/127.0.0.1:7447", secure="certs", role="planner") as c:
        c.solve(...)          # allowed: planner
        c.swap_problem(...)   # DeniedError (code "denied") before anything is sent

Messages are the pydantic models of schemas.messages: replies come back validated.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from schemas.keys import (
    ALIVE,
    ERROR,
    JSON,
    NEIGHBOURS,
    OBSTACLES,
    PLAN,
    PREFIX,
    PROBLEM,
    SOLVE,
    STATE,
    SWAP,
    instance_of,
    key,
)
from schemas.messages import (
    Detail,
    ErrorReply,
    NeighbourReport,
    ObstacleUpdate,
    ObstacleUpdates,
    Plan,
    ProblemInfo,
    ProblemSwap,
    SolveReply,
    SolveRequest,
    StateUpdate,
)
from schemas.session import (
    DEFAULT_ENDPOINT,
    DEFAULT_SECURE_ENDPOINT,
    Mode,
    Role,
    allowed,
    open_session,
    zenoh_config,
)

__all__ = [
    "Client",
    "GraphmpcError",
    "UnknownInstanceError",
    "ReplyTimeoutError",
    "DeniedError",
    "UnknownInstance",
    "StateStream",
    "Subscription",
    "solve_body",
    "DEFAULT_ENDPOINT",
]

M = TypeVar("M", bound=BaseModel)
State = Mapping[str, Sequence[float]]


class GraphmpcError(Exception):
    """An ErrorReply from the service (or a client-side failure with the same shape)."""

    def __init__(self, code: str, message: str, path: str | None = None, instance: str = ""):
        where = f" at {path}" if path else ""
        super().__init__(f"{instance + ': ' if instance else ''}{code}{where}: {message}")
        self.code = code
        self.message = message
        self.path = path
        self.instance = instance

    @classmethod
    def from_reply(cls, err: ErrorReply, instance: str = "") -> GraphmpcError:
        kind = UnknownInstanceError if err.code == "unknown_instance" else cls
        return kind(err.code, err.message, err.path, instance)


class UnknownInstanceError(GraphmpcError):
    """No service on the network serves the instance (no alive token, no queryable)."""


class ReplyTimeoutError(GraphmpcError):
    """The instance is alive but did not answer within the timeout (code 'timeout')."""


class DeniedError(GraphmpcError):
    """The client's role may not do this (code 'denied'); raised before anything is sent.

    Zenoh's access control drops a denied message without telling the sender (a query gets no
    reply at all), so the client checks its role against the same table the service enforces
    (schemas/session.py ROLE_RIGHTS) and says so at once.
    """


UnknownInstance = UnknownInstanceError  # the short name docs/zenoh.md uses


def _error_of(payload: bytes, instance: str) -> GraphmpcError:
    try:
        return GraphmpcError.from_reply(ErrorReply.model_validate_json(payload), instance)
    except ValidationError:
        text = payload[:500].decode("utf-8", "replace")
        if text == "Timeout":  # zenoh's own error reply when the query times out
            return ReplyTimeoutError("timeout", "no reply within the timeout", None, instance)
        return GraphmpcError("internal", f"unparseable error reply: {text}", None, instance)


class Subscription:
    """A live subscription; close() to stop the callbacks."""

    def __init__(self, subscribers: list[Any]):
        self._subscribers = subscribers

    def close(self) -> None:
        for s in self._subscribers:
            try:
                s.undeclare()
            except zenoh.ZError:
                pass  # the session is already closed
        self._subscribers = []

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class StateStream:
    """Puts StateUpdates on graphmpc/@v1/<instance>/state through one declared publisher."""

    def __init__(self, session: zenoh.Session, instance: str):
        self.instance = instance
        self.seq = 0
        self._publisher = session.declare_publisher(key(instance, STATE), encoding=JSON)

    def send(self, state: State, t: float, seq: int | None = None, **extra: Any) -> int:
        """Put one state (extra: obstacles=, reference= as in SolveRequest); returns its seq."""
        seq = self.seq if seq is None else seq
        msg = StateUpdate(state=_plain(state), t=t, seq=seq, **extra)
        self._publisher.put(msg.model_dump_json(exclude_none=True))
        self.seq = seq + 1
        return seq

    def close(self) -> None:
        try:
            self._publisher.undeclare()
        except zenoh.ZError:
            pass

    def __enter__(self) -> StateStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _plain(state: State) -> dict[str, list[float]]:
    # numpy arrays and tuples are fine to pass; the wire wants lists of floats.
    return {k: [float(x) for x in v] for k, v in state.items()}


class Client:
    """A Zenoh session talking to graphmpc services.

    connect: endpoint(s) of a service or router. mode "client" goes through that one node;
    "peer" also talks to other peers directly. timeout (s) is the default per query.
    secure: the directory of `graphmpc certs` (ca.pem, <role>.pem, <role>.key) for a service
    started with --secure; role: the certificate to present (viewer, planner or operator).
    """

    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        *,
        timeout: float = 10.0,
        mode: Mode = "client",
        config_path: str | None = None,
        secure: str | None = None,
        role: Role = "viewer",
    ):
        if connect is None:
            connect = DEFAULT_SECURE_ENDPOINT if secure else DEFAULT_ENDPOINT
        endpoints = [connect] if isinstance(connect, str) else list(connect)
        config = zenoh_config(
            mode=mode,
            listen=[],
            connect=endpoints,
            config_path=config_path,
            secure=secure,
            role=role,
        )
        self.session = open_session(config)
        self.timeout = timeout
        self.role: Role | None = role if secure else None

    def _check(self, flow_message: str, suffix: str, instance: str) -> None:
        """DeniedError if the role may not send this (see DeniedError)."""
        if self.role is None or allowed(self.role, "ingress", flow_message, suffix):
            return
        verb = {"query": "query", "put": "put on", "declare_subscriber": "subscribe to"}
        raise DeniedError(
            "denied",
            f"role {self.role} may not {verb.get(flow_message, flow_message)} "
            f"{key(instance, suffix)} (the service's access control drops it; "
            "docs/security.md lists what each role may do)",
            None,
            instance,
        )

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------ queries

    def solve(
        self,
        instance: str,
        state: State,
        t: float = 0.0,
        *,
        obstacles: Iterable[ObstacleUpdate | Mapping[str, Any]] | None = None,
        reference: list[State] | None = None,
        detail: Detail = "full",
        timeout: float | None = None,
    ) -> SolveReply:
        """One solve of x0 = state at time t; GraphmpcError if the service rejects it.

        detail (SolveRequest.detail): "full" (everything, the default), "plan" (controls and
        states, no residuals, constraints, reference or obstacles) or "first_control"
        (controls == [u_0], no states): what the reply carries, and its size.
        """
        body = solve_body(state, t, obstacles, reference, detail)
        return SolveReply.model_validate_json(self.request(instance, SOLVE, body, timeout))

    def get_problem(self, instance: str, *, timeout: float | None = None) -> ProblemInfo:
        """The problem in force: its YAML, state layout and factor names."""
        return ProblemInfo.model_validate_json(self.request(instance, PROBLEM, None, timeout))

    def get_neighbours(self, instance: str, *, timeout: float | None = None) -> NeighbourReport:
        """Whom the instance hears (docs/fleet.md): each neighbour's latest believed plan, its
        slot and liveliness, and the plans believed and ignored by reason."""
        payload = self.request(instance, NEIGHBOURS, None, timeout)
        return NeighbourReport.model_validate_json(payload)

    def swap_problem(
        self, instance: str, yaml_text: str, *, timeout: float | None = None
    ) -> ProblemInfo:
        """Replace the problem; GraphmpcError code invalid_problem (old one kept) if it is bad.

        A swap also resets the warm start and the obstacle estimates.
        """
        body = ProblemSwap(yaml=yaml_text).model_dump_json().encode()
        return ProblemInfo.model_validate_json(self.request(instance, SWAP, body, timeout))

    def request(
        self, instance: str, suffix: str, payload: bytes | None, timeout: float | None = None
    ) -> bytes:
        """A raw query on graphmpc/@v1/<instance>/<suffix>; the reply's JSON bytes.

        The first good reply wins. An unknown_instance error from one service does not hide the
        good reply of another (several services can share a network), so it is kept as the
        answer only if nothing better arrives.
        """
        self._check("query", suffix, instance)
        timeout = self.timeout if timeout is None else timeout
        # No consolidation: zenoh's default holds every reply until the query completes, which
        # costs latency and lets one silent node delay a good answer until the timeout.
        kwargs: dict[str, Any] = {"timeout": timeout, "consolidation": zenoh.ConsolidationMode.NONE}
        if payload is not None:
            kwargs |= {"payload": payload, "encoding": JSON}
        unknown: GraphmpcError | None = None
        # Zenoh's own timer may fire late on a loaded machine: a reply after the timeout is a
        # timeout all the same (the timeout is the caller's contract, not a hint)
        deadline = time.monotonic() + timeout
        for reply in self.session.get(key(instance, suffix), **kwargs):
            if reply.ok is not None:
                if time.monotonic() > deadline:
                    raise ReplyTimeoutError(
                        "timeout", f"the reply came after the {timeout:g} s timeout", None, instance
                    )
                return reply.ok.payload.to_bytes()
            err = _error_of(reply.err.payload.to_bytes(), instance)
            if isinstance(err, UnknownInstanceError):
                unknown = err
                continue
            if isinstance(err, ReplyTimeoutError) and unknown is not None:
                break
            raise err
        if unknown is not None:
            raise unknown
        if not self.is_alive(instance):
            raise UnknownInstanceError(
                "unknown_instance", f"nobody holds {key(instance, ALIVE)}", None, instance
            )
        hint = " (a secured service drops what the role may not do)" if self.role else ""
        raise ReplyTimeoutError("timeout", f"no reply within {timeout:g} s{hint}", None, instance)

    # ------------------------------------------------------------------------ puts and subs

    def stream_state(self, instance: str) -> StateStream:
        """A publisher of StateUpdates; the service answers each on `plan` (newest wins)."""
        self._check("put", STATE, instance)
        return StateStream(self.session, instance)

    def set_obstacles(
        self, instance: str, updates: Iterable[ObstacleUpdate | Mapping[str, Any]]
    ) -> None:
        """Obstacle measurements, applied at the instance's next solve.

        A put has no reply: a bad update (e.g. unknown name) is reported on the instance's
        `error` key (subscribe_plan(..., on_error=...) receives it).
        """
        self._check("put", OBSTACLES, instance)
        msg = ObstacleUpdates(obstacles=[_obstacle(u) for u in updates])
        self.session.put(key(instance, OBSTACLES), msg.model_dump_json(), encoding=JSON)

    def subscribe_plan(
        self,
        instance: str,
        callback: Callable[[Plan], Any],
        on_error: Callable[[GraphmpcError], Any] | None = None,
    ) -> Subscription:
        """callback(Plan) for every plan of the instance ('*' for all instances).

        on_error gets the ErrorReply of a rejected state or obstacle put. Callbacks run on
        Zenoh's thread: keep them short.
        """

        def on_plan(sample: zenoh.Sample) -> None:
            try:
                plan = Plan.model_validate_json(sample.payload.to_bytes())
            except ValidationError:
                return  # not ours to judge; a newer service may publish more fields
            callback(plan)

        subs = [self.session.declare_subscriber(key(instance, PLAN), on_plan)]
        if on_error is not None:

            def on_err(sample: zenoh.Sample) -> None:
                name = instance_of(str(sample.key_expr), ERROR) or instance
                on_error(_error_of(sample.payload.to_bytes(), name))

            subs.append(self.session.declare_subscriber(key(instance, ERROR), on_err))
        return Subscription(subs)

    # ---------------------------------------------------------------------------- discovery

    def instances(self, timeout: float = 2.0) -> list[str]:
        """Names of every instance holding an alive token on the network."""
        names = set()
        for reply in self.session.liveliness().get(f"{PREFIX}/*/{ALIVE}", timeout=timeout):
            if reply.ok is not None:
                name = instance_of(str(reply.ok.key_expr), ALIVE)
                if name:
                    names.add(name)
        return sorted(names)

    def is_alive(self, instance: str, timeout: float = 2.0) -> bool:
        replies = self.session.liveliness().get(key(instance, ALIVE), timeout=timeout)
        return any(r.ok is not None for r in replies)

    def wait_for(self, instance: str, timeout: float = 10.0) -> None:
        """Block until the instance is alive; UnknownInstanceError after timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.is_alive(instance, timeout=1.0):
                return
            time.sleep(0.05)
        raise UnknownInstanceError(
            "unknown_instance", f"not alive after {timeout:g} s", None, instance
        )


def solve_body(
    state: State,
    t: float = 0.0,
    obstacles: Iterable[ObstacleUpdate | Mapping[str, Any]] | None = None,
    reference: list[State] | None = None,
    detail: Detail = "full",
) -> bytes:
    """The SolveRequest JSON Client.solve sends (validated here: the models are shared)."""
    req = SolveRequest(
        state=_plain(state),
        t=t,
        obstacles=[_obstacle(o) for o in obstacles] if obstacles is not None else None,
        reference=[_plain(r) for r in reference] if reference is not None else None,
        detail=detail,
    )
    # a full request leaves detail out: what it was before there was one (any service)
    exclude = {"detail"} if detail == "full" else None
    return req.model_dump_json(exclude_none=True, exclude=exclude).encode()


def _obstacle(o: ObstacleUpdate | Mapping[str, Any]) -> ObstacleUpdate:
    return o if isinstance(o, ObstacleUpdate) else ObstacleUpdate.model_validate(dict(o))
