"""The simulated vehicle's MAVLink link: one UDP socket, MAVLink 2 framing (pymavlink), peers.

Like PX4's UDP link it sends to its configured targets (where MAVSDK or a GCS listens) and to
whoever has sent to it; it never blocks: a send nobody receives is dropped, as UDP does.
"""

from __future__ import annotations

import logging
import select
import socket
from collections.abc import Callable, Sequence

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("graphmpc.sim")

# Datagrams read per wake-up: bounded, so a flood cannot starve the physics.
MAX_DATAGRAMS_PER_WAKEUP = 200


def parse_endpoint(text: str) -> tuple[str, int]:
    """'HOST:PORT' (or 'udp://HOST:PORT') -> (host, port)."""
    s = text.split("://", 1)[-1]
    host, _, port = s.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class UdpLink:
    """A non-blocking MAVLink-over-UDP endpoint (system `sysid`, component 1)."""

    def __init__(self, targets: Sequence[str], bind: str, sysid: int) -> None:
        self.targets = [parse_endpoint(t) for t in targets]
        self.bind = parse_endpoint(bind)
        self.sysid = sysid
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.peers: set[tuple[str, int]] = set()
        self._sock: socket.socket | None = None

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    @property
    def port(self) -> int:
        """The UDP port the vehicle receives on (bound by open())."""
        if self._sock is None:
            raise RuntimeError("not started")
        return self._sock.getsockname()[1]

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(self.bind)
        sock.setblocking(False)
        self._sock = sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def wait_readable(self, timeout: float) -> bool:
        """Block up to timeout seconds for a datagram (False on timeout or a closed link)."""
        if self._sock is None:
            return False
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return False  # closed under us by stop()
        return bool(ready)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        if self._sock is None:
            return
        try:
            buf = msg.pack(self.mav)
        except Exception:  # noqa: BLE001 - a bad field must not kill the vehicle
            log.exception("sim: cannot pack %s", msg.get_type())
            return
        for addr in {*self.targets, *self.peers}:
            try:
                self._sock.sendto(buf, addr)
            except OSError:
                pass  # nobody listening there (yet): UDP, like PX4, does not care

    def receive(self, handle: Callable[[mavlink.MAVLink_message], None]) -> int:
        """Parse what has arrived (bounded) and hand each message to handle; returns the count.

        Garbage on the wire and a handler's exception are logged, never fatal.
        """
        n = 0
        for _ in range(MAX_DATAGRAMS_PER_WAKEUP):
            if self._sock is None:
                return n
            try:
                data, addr = self._sock.recvfrom(4096)
            except BlockingIOError:
                return n
            except ConnectionRefusedError:
                continue
            except OSError:
                return n  # closed by stop()
            self.peers.add(addr)
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - garbage on the wire is not fatal
                continue
            for msg in msgs:
                n += 1
                try:
                    handle(msg)
                except Exception:  # noqa: BLE001
                    log.exception("sim: handling %s", msg.get_type())
        return n
