"""Build the zenoh.Config of a graphmpc session (service, router, client, benchmark).

Multicast scouting is switched off unless a --config file sets it: a service started on a laptop
must not announce itself to (or discover) the whole LAN. Peers and clients find each other through
the explicit listen/connect endpoints instead.

`secure=DIR` (the `--secure DIR` option) turns on Zenoh's own security, nothing home-made: mutual
TLS with the certificates of `graphmpc certs DIR`, and on nodes that listen (service, router)
Zenoh's access control with one subject per role, matched on the certificate's common name.
docs/security.md has the how and why; `ROLE_RIGHTS` below is the whole policy.
"""

from __future__ import annotations

import atexit
import json
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from schemas.keys import PREFIX

if TYPE_CHECKING:
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_SECURE_ENDPOINT = "tls/127.0.0.1:7447"
Mode = Literal["peer", "client", "router"]
Role = Literal["viewer", "planner", "operator"]
ROLES: tuple[Role, ...] = ("viewer", "planner", "operator")
SERVICE = "service"  # the CN of the service's (and router's) own certificate

# What each role may do, cumulatively (a planner may do what a viewer may, and more), as seen by
# the node that enforces it: "ingress" is what the role sends, "egress" what it may receive.
# Key suffixes are under graphmpc/@v1/*/ (every instance). Zenoh's ACL sees key expressions and
# message kinds, never payloads: that is why a swap has its own key.
_VIEWER = [
    ("ingress", ["declare_subscriber"], ["plan", "status", "setpoint", "error"]),
    ("egress", ["put"], ["plan", "status", "setpoint", "error"]),
    ("ingress", ["query"], ["problem", "neighbours"]),
    ("egress", ["reply"], ["problem", "neighbours"]),
    ("ingress", ["liveliness_query", "declare_liveliness_subscriber"], ["alive"]),
    ("egress", ["liveliness_token", "reply"], ["alive"]),
]
_PLANNER = [
    ("ingress", ["query"], ["solve"]),
    ("egress", ["reply"], ["solve"]),
    ("ingress", ["put"], ["state", "obstacles"]),
]
_OPERATOR = [
    ("ingress", ["query"], ["problem/swap"]),
    ("egress", ["reply"], ["problem/swap"]),
]
ROLE_RIGHTS: dict[str, list[tuple[str, list[str], list[str]]]] = {
    "viewer": _VIEWER,
    "planner": _VIEWER + _PLANNER,
    "operator": _VIEWER + _PLANNER + _OPERATOR,
}
_ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
]  # fmt: skip


class ConfigError(ValueError):
    """A zenoh configuration that cannot work (bad file, client mode without --connect, ...)."""


def zenoh_config(
    *,
    mode: Mode = "peer",
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_path: str | Path | None = None,
    secure: str | Path | None = None,
    role: Role | Literal["service"] = SERVICE,
) -> zenoh.Config:
    """A zenoh.Config: the file (if any), then mode/listen/connect over it.

    listen None keeps the file's listen endpoints (or zenoh's default for the mode); an empty
    list listens nowhere. Client mode cannot listen, so listen is ignored there.
    secure: the directory of `graphmpc certs`; role: whose certificate this node presents
    ("service" for services and routers, which also listen with it and enforce the ACL).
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
    if secure is not None:
        _secure(config, Path(secure), role, mode)
    return config


def _secure(config: zenoh.Config, directory: Path, role: str, mode: Mode) -> None:
    if role != SERVICE and role not in ROLES:
        raise ConfigError(f"role {role!r}: expected one of {', '.join(ROLES)} (or {SERVICE})")
    files = {"ca": directory / "ca.pem", "pem": directory / f"{role}.pem"}
    files["key"] = directory / f"{role}.key"
    for path in files.values():
        if not path.is_file():
            raise ConfigError(f"--secure {directory}: {path} is missing (make it: graphmpc certs)")
    # Plain tcp/ beside tls/ would be a way round the certificates: every endpoint must be TLS.
    for section in ("listen/endpoints", "connect/endpoints"):
        if section.startswith("listen") and mode == "client":
            continue  # a client does not listen
        endpoints = _get(config, section) or []
        if isinstance(endpoints, dict):  # per-mode lists: only this mode's apply
            endpoints = endpoints.get(mode) or []
        plain = [e for e in endpoints if not str(e).startswith("tls/")]
        if plain:
            raise ConfigError(
                f"--secure: {section.split('/')[0]} endpoint {plain[0]} is not TLS "
                f"(use tls/HOST:PORT, e.g. {DEFAULT_SECURE_ENDPOINT})"
            )
    tls = {
        "root_ca_certificate": str(files["ca"]),
        "enable_mtls": True,
        "connect_certificate": str(files["pem"]),
        "connect_private_key": str(files["key"]),
        "verify_name_on_connect": True,
    }
    if role == SERVICE:
        tls |= {"listen_certificate": str(files["pem"]), "listen_private_key": str(files["key"])}
    config.insert_json5("transport/link/tls", json.dumps(tls))
    config.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    if role == SERVICE and mode != "client":
        config.insert_json5("access_control", json.dumps(access_control()))


def access_control() -> dict:
    """Zenoh's access_control section: default deny, one subject per certificate CN."""
    rules, policies = [], []
    subjects = [{"id": r, "cert_common_names": [r]} for r in (*ROLES, SERVICE)]
    for role, rights in ROLE_RIGHTS.items():
        ids = []
        for i, (flow, messages, suffixes) in enumerate(rights):
            rule_id = f"{role}-{i}"
            ids.append(rule_id)
            rules.append(
                {
                    "id": rule_id,
                    "messages": messages,
                    "flows": [flow],
                    "permission": "allow",
                    "key_exprs": [f"{PREFIX}/*/{s}" for s in suffixes],
                }
            )
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    # `**` does not match the verbatim chunk `@v1`: every key expression names PREFIX itself.
    # Every role may learn what the service declares (without it a client in client mode would
    # not route its puts and queries); declarations carry key expressions, no data.
    rules.append(
        {
            "id": "declarations",
            "messages": ["declare_subscriber", "declare_queryable"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{PREFIX}/**"],
        }
    )
    # Services and routers among themselves (their own certificate): everything graphmpc.
    rules.append(
        {
            "id": "infrastructure",
            "messages": _ALL_MESSAGES,
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{PREFIX}/**"],
        }
    )
    policies.append({"id": "declarations", "rules": ["declarations"], "subjects": list(ROLES)})
    policies.append({"id": SERVICE, "rules": ["infrastructure"], "subjects": [SERVICE]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def allowed(role: str, flow: str, message: str, suffix: str) -> bool:
    """Whether ROLE_RIGHTS lets role do message on graphmpc/@v1/*/suffix (clients ask first)."""
    if role == SERVICE:
        return True
    return any(
        f == flow and message in messages and suffix in suffixes
        for f, messages, suffixes in ROLE_RIGHTS.get(role, [])
    )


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
    import os

    import zenoh

    if os.environ.get("RUST_LOG"):  # zenoh's own log (e.g. its access-control decisions)
        zenoh.try_init_log_from_env()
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
