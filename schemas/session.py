"""Build the zenoh.Config of a graphmpc session (service, router, client, benchmark).

Multicast scouting is switched off unless a --config file sets it: a service started on a laptop
must not announce itself to (or discover) the whole LAN. Peers and clients find each other through
the explicit listen/connect endpoints instead.
"""

from __future__ import annotations

import atexit
import json
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
Mode = Literal["peer", "client", "router"]


class ConfigError(ValueError):
    """A zenoh configuration that cannot work (bad file, client mode without --connect, ...)."""


def zenoh_config(
    *,
    mode: Mode = "peer",
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_path: str | Path | None = None,
) -> zenoh.Config:
    """A zenoh.Config: the file (if any), then mode/listen/connect over it.

    listen None keeps the file's listen endpoints (or zenoh's default for the mode); an empty
    list listens nowhere. Client mode cannot listen, so listen is ignored there.
    """
    import zenoh

    if config_path is not None:
        try:
            config = zenoh.Config.from_file(str(config_path))
        except Exception as e:  # zenoh raises ZError with a JSON5 parse message
            raise ConfigError(f"{config_path}: {e}") from None
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen is not None and mode != "client":
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    endpoints = _get(config, "connect/endpoints")
    if isinstance(endpoints, dict):  # zenoh also accepts per-mode endpoint lists
        endpoints = endpoints.get(mode)
    if mode == "client" and not endpoints:
        raise ConfigError("client mode needs --connect ENDPOINT (multicast scouting is off)")
    # A key the file did not set reads as null: only then do we decide.
    if _get(config, "scouting/multicast/enabled") is None:
        config.insert_json5("scouting/multicast/enabled", "false")
    return config


def _get(config: zenoh.Config, key: str) -> object:
    """The decoded value at key (get_json answers JSON text), None if unset or unknown."""
    try:
        return json.loads(config.get_json(key))
    except Exception:  # an unknown key path in this zenoh version
        return None


def open_session(config: zenoh.Config) -> zenoh.Session:
    """zenoh.open with the failure turned into a ConfigError that names the cause.

    The session is also closed when the interpreter exits: zenoh-python runs callbacks on
    non-daemon threads, so a script that forgets close() would otherwise hang at exit.
    """
    import zenoh

    try:
        session = zenoh.open(config)
    except Exception as e:  # e.g. the listen port is taken, a connect endpoint is unreachable
        raise ConfigError(f"cannot open the zenoh session: {e}") from None
    _close_at_exit(session)
    return session


def _close_at_exit(session: zenoh.Session) -> None:
    # A strong reference (zenoh sessions take no weakref); a closed session is a no-op here.
    def close() -> None:
        if not session.is_closed():
            session.close()

    # threading's hook runs before the interpreter joins non-daemon threads (atexit runs
    # after, too late); it is what concurrent.futures uses.
    register = getattr(threading, "_register_atexit", None)
    try:
        if register is not None:
            register(close)
        else:  # pragma: no cover - other Pythons
            atexit.register(close)
    except RuntimeError:  # the interpreter is already shutting down
        pass
