"""graphmpc dashboard: the Viser page for any graphmpc service on the network."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

HELP = "open the live dashboard (3D scene, factor graph, residuals) for a running service"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="zenoh endpoint of a service or router (default tcp/127.0.0.1:7447; with --secure "
        "tls/127.0.0.1:7447)",
    )
    p.add_argument(
        "--secure",
        metavar="DIR",
        help="connect with the viewer certificate of `graphmpc certs DIR` (docs/security.md)",
    )
    p.add_argument(
        "--instance", help="instance to show first (default: the first one that announces itself)"
    )
    p.add_argument(
        "--port", type=int, default=8080, help="HTTP port; 0 picks a free one (default 8080)"
    )
    p.add_argument(
        "--host", default="127.0.0.1", help="address to serve the page on (default 127.0.0.1)"
    )
    p.add_argument("--scene-hz", type=float, default=25.0, help="3D redraw cap (default 25)")
    p.add_argument(
        "--nice",
        type=int,
        default=10,
        help="lower this process's CPU priority by N so a solver on the same machine always "
        "wins the cores (default 10; 0 keeps it)",
    )
    p.add_argument("--plots-hz", type=float, default=3.0, help="heatmap redraw cap (default 3)")


def main(args: argparse.Namespace) -> int:
    import os

    from schemas.session import DEFAULT_ENDPOINT, DEFAULT_SECURE_ENDPOINT
    from web.app import Dashboard

    if args.connect is None:
        args.connect = DEFAULT_SECURE_ENDPOINT if args.secure else DEFAULT_ENDPOINT
    if args.nice > 0:
        os.nice(args.nice)
    if args.scene_hz <= 0 or args.plots_hz <= 0:
        print("graphmpc dashboard: --scene-hz and --plots-hz must be > 0", file=sys.stderr)
        return 2
    session = None
    if args.secure:
        try:
            session = _secure_session(args.connect, args.secure)
        except Exception as e:  # noqa: BLE001 - a bad directory or no service: say which, exit 2
            print(f"graphmpc dashboard: {e}", file=sys.stderr)
            return 2
    try:
        dash = Dashboard(
            session=session,
            connect=args.connect,
            instance=args.instance,
            port=args.port,
            host=args.host,
            scene_hz=args.scene_hz,
            plots_hz=args.plots_hz,
        ).start()
    except Exception as e:  # zenoh or the HTTP server could not start: say which, exit 2
        print(f"graphmpc dashboard: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    # a shell that starts background jobs without job control ignores SIGINT in them (`cmd &` in
    # a script): Ctrl-C / kill -INT still stop the dashboard
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        # Scripts and tests read the URL from this line: the port is the one actually bound.
        print(f"graphmpc dashboard: {dash.url} (zenoh {args.connect})", flush=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        dash.close()
        if session is not None:
            session.close()
        s = dash.stats
        # One line for scripts (web/measure.py reads it): how the page kept up with the stream.
        print(
            f"graphmpc dashboard: drew {s.frames} frames from {s.plans_received} plans "
            f"(skipped {s.skipped}), {s.plot_updates} heatmap updates, "
            f"{s.frames / max(s.seconds, 1e-9):.1f} frames/s over {s.seconds:.1f} s",
            flush=True,
        )
    return 0


def _secure_session(connect: str, secure: str, wait_s: float = 60.0):
    """A client session with the viewer certificate (the ACL lets it subscribe and read the
    problem); Feed opens only plain sessions itself, so this one is handed over. Retried for a
    while as Feed retries a plain one: `graphmpc run` starts the page before its service."""
    import time

    from schemas.session import ConfigError, open_session, zenoh_config

    config_error = None
    deadline = time.monotonic() + wait_s
    while True:
        try:
            # a zenoh.Config is consumed by zenoh.open: build one per attempt
            config = zenoh_config(mode="client", connect=[connect], secure=secure, role="viewer")
            return open_session(config)
        except ConfigError as e:
            config_error = e
            if "cannot open" not in str(e) or time.monotonic() > deadline:
                raise config_error from None
            time.sleep(0.5)
