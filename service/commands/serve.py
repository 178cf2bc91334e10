"""graphmpc serve FILE...: serve problems over Zenoh (docs/zenoh.md) until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import sys

from service.commands.bridge_flags import add_policy_arguments, policy_arguments

HELP = "serve problems over Zenoh: solve queryable, state->plan stream, obstacles, problem swap"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", help="problem YAML files, one instance each")
    p.add_argument("--instance", help="instance name (default: the problem's name; one file only)")
    p.add_argument(
        "--instance-prefix",
        metavar="P",
        help="name every instance P-<problem name> (several vehicles on one network)",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on, repeatable (default tcp/127.0.0.1:7447; "
        "ignored in client mode)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (a router or peer), repeatable",
    )
    p.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default="peer",
        help="Zenoh session mode (default peer)",
    )
    p.add_argument(
        "--config", metavar="ZENOH.json5", help="zenoh config file; the flags above override it"
    )
    p.add_argument(
        "--secure",
        metavar="DIR",
        help="mutual TLS + role access control with the certificates of `graphmpc certs DIR` "
        "(docs/security.md); endpoints must be tls/ (default tls/127.0.0.1:7447)",
    )
    p.add_argument(
        "--limits",
        metavar="FILE",
        help="YAML/JSON of what one request may cost (docs/security.md lists the defaults)",
    )
    p.add_argument(
        "--queue",
        type=int,
        default=None,
        metavar="N",
        help="solve queries queued per instance before replying busy (default 16)",
    )
    p.add_argument(
        "--log",
        default="info",
        choices=("debug", "info", "warning", "error"),
        help="log level (default info)",
    )
    bridge = p.add_argument_group("MAVSDK bridge (service/bridge/)")
    bridge.add_argument(
        "--mavsdk",
        metavar="URL",
        help="e.g. udpin://0.0.0.0:14540: fly the plan through MAVSDK offboard",
    )
    bridge.add_argument("--offboard", action="store_true", help="arm and start offboard")
    bridge.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="bridge tick rate (default: the problem's solver rate)",
    )
    add_policy_arguments(bridge, failsafe="hover")


def _instances(args: argparse.Namespace) -> list[tuple[str, object, str]]:
    """(instance, Problem, yaml) per file; ProblemError propagates with its field paths."""
    from pathlib import Path

    from schemas.load import ProblemError, parse_problem

    if args.instance and len(args.files) > 1:
        raise SystemExit("graphmpc serve: --instance names one problem; use --instance-prefix")
    if args.instance and args.instance_prefix:
        raise SystemExit("graphmpc serve: give --instance or --instance-prefix, not both")
    out = []
    for path in args.files:
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise ProblemError(path, [f"cannot read: {e.strerror}"]) from None
        problem = parse_problem(text, path)
        name = args.instance or problem.name
        if args.instance_prefix:
            name = f"{args.instance_prefix}-{problem.name}"
        out.append((name, problem, text))
    return out


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log.upper(), format="%(asctime)s %(name)s: %(message)s")
    from schemas.load import ProblemError
    from schemas.session import DEFAULT_ENDPOINT, DEFAULT_SECURE_ENDPOINT, ConfigError
    from service.server import DEFAULT_QUEUE, Service
    from service.server.limits import Limits

    if args.queue is not None and args.queue < 1:
        print("graphmpc serve: --queue must be >= 1", file=sys.stderr)
        return 2
    if args.mavsdk and len(args.files) > 1:
        print("graphmpc serve: --mavsdk drives one vehicle: give one problem file", file=sys.stderr)
        return 2
    try:
        problems = _instances(args)
    except ProblemError as e:
        print(e, file=sys.stderr)
        return 2
    if args.mavsdk:
        from service.bridge import px4_refusal

        refusal = px4_refusal(problems[0][1])
        if refusal is not None:
            print(f"graphmpc serve: {refusal}", file=sys.stderr)
            return 2
    listen = args.listen
    if listen is None and args.config is None:
        listen = [DEFAULT_SECURE_ENDPOINT if args.secure else DEFAULT_ENDPOINT]
    try:
        limits = Limits.load(args.limits) if args.limits else Limits()
    except ValueError as e:
        print(f"graphmpc serve: --limits {e}", file=sys.stderr)
        return 2
    try:
        service = Service(
            problems,
            listen=listen,
            connect=args.connect,
            mode=args.mode,
            config_path=args.config,
            max_queue=args.queue or DEFAULT_QUEUE,
            secure=args.secure,
            limits=limits,
        )
        service.start()
    except (ConfigError, ValueError) as e:
        print(f"graphmpc serve: {e}", file=sys.stderr)
        return 2
    bridge = None
    try:
        if args.mavsdk:
            try:
                bridge = _start_bridge(service, problems[0][0], args)
            except ValueError as e:  # a bad bridge option: it names the field
                print(f"graphmpc serve: --mavsdk: {e}", file=sys.stderr)
                return 2
        if args.mode == "client":
            where = "via " + (", ".join(args.connect) or "config endpoints")
        else:
            where = ", ".join(listen or []) or "config endpoints"
        for name in service.instances:
            # Tests and scripts wait for this line: the alive token is declared by now.
            print(f"graphmpc serve: ready {name} ({args.mode}, {where})", flush=True)
        service.wait()
    finally:
        if bridge is not None:
            bridge.stop()
        service.close()
    return 0


def _start_bridge(service, name: str, args: argparse.Namespace):
    try:
        from service.bridge import start_bridge
    except ImportError as e:
        raise SystemExit(f"graphmpc serve: --mavsdk needs service/bridge/: {e}") from None
    inst = service.instances[name]
    return start_bridge(
        inst.claim("bridge"),  # network solves get their own solver; network state is refused
        lambda: inst.problem,  # re-read each tick: a swapped problem's bounds apply
        name,
        args.mavsdk,
        offboard=args.offboard,
        rate_hz=args.rate,
        publish=inst.publish,
        **policy_arguments(args),
        prepare=inst.prepare,  # the claimed solve's preparation phase, between ticks
    )
