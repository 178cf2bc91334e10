"""The dashboard's only input: a Zenoh subscriber that keeps the newest message per key.

Zenoh callbacks store raw bytes and return; parsing happens when a render thread asks, at most
once per message, so a dashboard that renders slower than plans arrive drops frames instead of
queueing them and never pushes back on the service.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from typing import Generic, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from schemas.messages import Plan, ProblemInfo, Setpoint, Status

PREFIX = "graphmpc/@v1"
KINDS: dict[str, type[BaseModel]] = {"plan": Plan, "setpoint": Setpoint, "status": Status}

M = TypeVar("M", bound=BaseModel)


class Channel(Generic[M]):
    """The newest payload on one key expression, parsed lazily into its message type."""

    def __init__(self, model: type[M]) -> None:
        self._model = model
        self._lock = threading.Lock()
        self._raw: bytes | None = None
        self._version = 0
        self._parsed: tuple[int, M | None] = (0, None)
        self._arrivals: deque[float] = deque(maxlen=64)
        self.error = ""

    def put(self, payload: bytes) -> None:
        with self._lock:
            self._raw = payload
            self._version += 1
            self._arrivals.append(time.monotonic())

    @property
    def received(self) -> int:
        return self._version

    def get(self) -> tuple[int, M | None]:
        """(version, message): version grows by one per arrival, so a reader that skipped some
        can tell how many it dropped."""
        with self._lock:
            version, raw = self._version, self._raw
            if self._parsed[0] == version or raw is None:
                return self._parsed
        try:
            msg: M | None = self._model.model_validate_json(raw)
            self.error = ""
        except ValidationError as e:  # a service speaking another schema version: say so, go on
            msg = None
            self.error = f"{self._model.__name__}: {e.errors(include_url=False)[0]['msg']}"
        with self._lock:
            if version >= self._parsed[0]:
                self._parsed = (version, msg)
            return self._parsed

    def rate_hz(self, window_s: float = 2.0) -> float:
        """Arrival rate over the recent window; zero once messages stop."""
        now = time.monotonic()
        with self._lock:
            recent = [t for t in self._arrivals if now - t <= window_s]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-6)


def client_config(connect: str) -> zenoh.Config:
    """Client mode to one endpoint, no multicast scouting: the dashboard joins the network the
    service is on and sends nothing elsewhere."""
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def instance_of(key: str) -> str | None:
    parts = key.split("/")
    return parts[2] if len(parts) >= 4 and f"{parts[0]}/{parts[1]}" == PREFIX else None


class Feed:
    """Subscribes to every instance's plan, setpoint and status, and to their liveliness."""

    def __init__(self, connect: str = "tcp/127.0.0.1:7447", session: zenoh.Session | None = None):
        self.connect = connect
        self._session = session
        self._own_session = session is None
        self._lock = threading.Lock()
        self._channels: dict[tuple[str, str], Channel] = {}
        self._alive: set[str] = set()
        self._decls: list = []
        self._stop = threading.Event()
        self._connector: threading.Thread | None = None
        self.error = ""  # why the session is not open yet, for the status panel

    @property
    def connected(self) -> bool:
        return bool(self._decls)

    def open(self) -> None:
        """Open the session now, or raise zenoh.ZError if the endpoint does not answer."""
        if self._session is None:
            self._session = zenoh.open(client_config(self.connect))
        self._declare(self._session)

    def open_in_background(self, retry_s: float = 1.0) -> None:
        """Keep trying to open the session, so the dashboard may start before the service."""
        try:
            self.open()
            return
        except zenoh.ZError as e:
            self.error = f"cannot reach zenoh at {self.connect} ({e}); retrying"

        def retry() -> None:
            while not self._stop.wait(retry_s):
                try:
                    self.open()
                    self.error = ""
                    return
                except zenoh.ZError:
                    continue

        self._connector = threading.Thread(target=retry, name="feed-connect", daemon=True)
        self._connector.start()

    def _declare(self, s: zenoh.Session) -> None:
        for kind in KINDS:
            handler = lambda sample, k=kind: self._on(k, sample)  # noqa: E731 - bind kind now
            self._decls.append(s.declare_subscriber(f"{PREFIX}/*/{kind}", handler))
        self._decls.append(
            s.liveliness().declare_subscriber(f"{PREFIX}/*/alive", self._on_alive, history=True)
        )

    def close(self) -> None:
        self._stop.set()
        if self._connector is not None:
            self._connector.join(timeout=5.0)
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be gone; closing anyway
                pass
        self._decls.clear()
        if self._own_session and self._session is not None:
            self._session.close()
        self._session = None

    def _on(self, kind: str, sample: zenoh.Sample) -> None:
        instance = instance_of(str(sample.key_expr))
        if instance is not None:
            self.channel(instance, kind).put(sample.payload.to_bytes())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        instance = instance_of(str(sample.key_expr))
        if instance is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._alive.discard(instance)
            else:
                self._alive.add(instance)

    def channel(self, instance: str, kind: str) -> Channel:
        with self._lock:
            ch = self._channels.get((instance, kind))
            if ch is None:
                ch = self._channels[(instance, kind)] = Channel(KINDS[kind])
            return ch

    def instances(self) -> list[str]:
        """Instances with a liveliness token, plus any that published a plan."""
        with self._lock:
            seen = {i for (i, k), ch in self._channels.items() if k == "plan" and ch.received}
            return sorted(self._alive | seen)

    def alive(self, instance: str) -> bool:
        with self._lock:
            return instance in self._alive

    def problem(self, instance: str, timeout: float = 2.0) -> ProblemInfo | None:
        """The problem in force, from the service's problem queryable; None if nobody answers."""
        if self._session is None:
            return None
        try:
            replies = self._session.get(f"{PREFIX}/{instance}/problem", timeout=timeout)
            for reply in replies:
                if reply.ok is not None:
                    return ProblemInfo.model_validate_json(reply.ok.payload.to_bytes())
        except (zenoh.ZError, ValidationError):
            return None
        return None
