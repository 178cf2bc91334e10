"""graphmpc router: a Zenoh router that services (client mode) and clients meet at."""

from __future__ import annotations

import argparse
import sys

HELP = "run a Zenoh router (services and clients connect to it in client mode)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to join, repeatable",
    )
    p.add_argument("--config", metavar="ZENOH.json5", help="zenoh config; flags override it")
    p.add_argument(
        "--secure",
        metavar="DIR",
        help="mutual TLS with service.pem of `graphmpc certs DIR`, and the role access control "
        "for the clients that connect here (docs/security.md); endpoints must be tls/",
    )


def main(args: argparse.Namespace) -> int:
    import signal
    import threading

    from schemas.session import (
        DEFAULT_ENDPOINT,
        DEFAULT_SECURE_ENDPOINT,
        ConfigError,
        open_session,
        zenoh_config,
    )

    listen = args.listen
    if listen is None and args.config is None:
        listen = [DEFAULT_SECURE_ENDPOINT if args.secure else DEFAULT_ENDPOINT]
    try:
        config = zenoh_config(
            mode="router",
            listen=listen,
            connect=args.connect,
            config_path=args.config,
            secure=args.secure,
        )
        session = open_session(config)
    except ConfigError as e:
        print(f"graphmpc router: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"graphmpc router: ready ({', '.join(listen or []) or 'config endpoints'})", flush=True)
    try:
        while not stop.wait(0.2):  # short waits: signal handlers run between them
            pass
    finally:
        session.close()
    return 0
