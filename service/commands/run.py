"""graphmpc run [FILE]: the one-command demo on the SIMULATED vehicle.

Starts the MAVLink quadrotor simulator (a thread), the graphmpc service with its Zenoh endpoint,
the MAVSDK bridge (takeoff, offboard) and the dashboard; prints one live status line; on Ctrl-C,
SIGTERM or --duration it lands the vehicle and shuts everything down.
"""

from __future__ import annotations

import argparse
import sys

from service.commands.serve import add_late_solve_arguments

HELP = "demo: simulated PX4-like vehicle + service + MAVSDK bridge + dashboard, flies FILE"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "file",
        nargs="?",
        default="problems/circle.yaml",
        help="problem YAML (default problems/circle.yaml)",
    )
    p.add_argument("--duration", type=float, metavar="S", help="land and stop after S seconds")
    p.add_argument("--no-dashboard", action="store_true", help="do not start the Viser page")
    p.add_argument("--dashboard-port", type=int, default=8080, help="Viser port (0: any free)")
    p.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint of the service (default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--secure",
        metavar="DIR",
        help="mutual TLS + role access control with `graphmpc certs DIR` (docs/security.md); "
        "the endpoint becomes tls/127.0.0.1:7447",
    )
    p.add_argument("--rate", type=float, metavar="HZ", help="control rate (default: problem's)")
    p.add_argument(
        "--failsafe",
        choices=("hover", "hold", "land"),
        default="hold",
        help="what the bridge commands when telemetry goes stale or solves fail",
    )
    p.add_argument(
        "--telemetry-timeout",
        type=float,
        default=0.3,
        metavar="S",
        help="failsafe when telemetry is older than this (default 0.3 s)",
    )
    p.add_argument(
        "--max-failures",
        type=int,
        default=3,
        metavar="K",
        help="failsafe after K failed or late solves in a row (default 3)",
    )
    add_late_solve_arguments(p)
    p.add_argument(
        "--gcs",
        action="append",
        default=[],
        metavar="HOST:PORT",
        help="also send the vehicle's MAVLink here, e.g. QGroundControl at 127.0.0.1:14550",
    )
    p.add_argument("--sim-rate", type=float, default=250.0, help="simulator physics rate, Hz")
    p.add_argument("--wind", type=float, nargs=3, metavar=("E", "N", "U"), help="wind, m/s ENU")
    p.add_argument("--noise", type=float, default=0.0, help="process noise, m/s^2 std")


class StatusLine:
    """One live line: rewritten in place on a terminal, one line a second when piped."""

    def __init__(self, out) -> None:  # noqa: ANN001 - a text stream
        self.out = out
        self.tty = out.isatty()
        self._width = 0
        self._last = 0.0

    @staticmethod
    def format(status, snap: dict, elapsed: float) -> str:  # noqa: ANN001 - a Status
        def m(x: float | None) -> str:
            return "  -  " if x is None else f"{x:5.2f}"

        return (
            f"[sim] t {elapsed:5.1f}s | {status.state:<9} | vehicle {snap['mode']:<8} "
            f"| tick {status.tick_hz:4.1f} Hz | solve {status.solve_ms:5.1f} ms "
            f"| err {m(status.tracking_error_m)} m | clearance {m(status.clearance_m)} m "
            f"| failsafe {status.failsafe or 'none'}"
        )

    def show(self, status, snap: dict, elapsed: float, final: bool = False) -> None:  # noqa: ANN001
        import time

        text = self.format(status, snap, elapsed)
        if self.tty:
            self.out.write("\r" + text.ljust(self._width) + ("\n" if final else ""))
            self._width = len(text)
        elif final or time.monotonic() - self._last >= 1.0:
            self._last = time.monotonic()
            self.out.write(text + "\n")
        self.out.flush()

    def note(self, text: str) -> None:
        self.out.write(("\n" if self.tty and self._width else "") + f"graphmpc run: {text}\n")
        self._width = 0
        self.out.flush()


def main(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading
    import time
    from pathlib import Path

    from schemas.load import ProblemError, parse_problem
    from schemas.problem import QuadrotorModel
    from schemas.session import DEFAULT_ENDPOINT
    from service.bridge import start_bridge
    from service.processes import free_udp_port, stop_process
    from service.server import Service
    from service.sim.vehicle import SIM_LABEL, SimVehicle

    # Warnings (failsafes) go to stderr; the status line owns stdout.
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s", stream=sys.stderr)
    try:
        text = Path(args.file).read_text()
        problem = parse_problem(text, args.file)
    except OSError as e:
        print(f"graphmpc run: {args.file}: {e.strerror}", file=sys.stderr)
        return 2
    except ProblemError as e:
        print(e, file=sys.stderr)
        return 2
    if not isinstance(problem.model, QuadrotorModel):
        print(f"graphmpc run: the simulator flies quadrotor problems, not {problem.model.type}")
        return 2

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    name = problem.name
    port = free_udp_port()
    listen = args.listen or (
        DEFAULT_ENDPOINT.replace("tcp/", "tls/", 1) if args.secure else DEFAULT_ENDPOINT
    )
    vehicle = service = handle = dash = None
    code = 0
    try:
        if not args.no_dashboard:
            # First, while this process has no threads yet (it forks); it retries until the
            # service is up.
            dash = _start_dashboard(listen, name, args.dashboard_port, args.secure)
        vehicle = SimVehicle.from_problem(
            problem,
            target=f"127.0.0.1:{port}",
            extra_targets=args.gcs,
            rate_hz=args.sim_rate,
            wind=args.wind,
            noise_std=args.noise,
        ).start()
        try:
            service = Service([(name, problem, text)], listen=[listen], secure=args.secure).start()
        except Exception as e:  # noqa: BLE001 - zenoh reports a taken port as a generic error
            print(f"graphmpc run: cannot serve on {listen}: {e} (try --listen)", file=sys.stderr)
            return 2
        inst = service.instances[name]
        print(f"graphmpc run: {SIM_LABEL} on udp {port}; service {name} on {listen}", flush=True)
        handle = start_bridge(
            inst.claim("bridge"),  # network solves get their own solver, network state refused
            problem,
            name,
            f"udpin://127.0.0.1:{port}",
            offboard=True,
            rate_hz=args.rate,
            failsafe=args.failsafe,
            publish=service.publisher(name),
            takeoff_altitude=float(problem.initial_state["p"][2]),
            telemetry_timeout_s=args.telemetry_timeout,
            max_failures=args.max_failures,
            plan_max_age_s=args.plan_max_age,
            divergence_m=args.divergence,
            prepare=inst.prepare,  # the claimed solve's preparation phase, between ticks
        )
        line = StatusLine(sys.stdout)
        t_start = time.monotonic()
        try:
            while not stop.wait(0.2):
                line.show(handle.status, vehicle.snapshot(), time.monotonic() - t_start)
                if args.duration is not None and time.monotonic() - t_start >= args.duration:
                    break
                if not handle.running:
                    code = 1
                    break
        except KeyboardInterrupt:
            pass
        # Land, and wait (bounded) for the touchdown so the demo ends on the ground.
        line.note("landing and shutting down")
        handle.stop(failsafe="land")
        end = time.monotonic() + 20.0
        while time.monotonic() < end and not vehicle.snapshot()["on_ground"]:
            try:
                line.show(handle.status, vehicle.snapshot(), time.monotonic() - t_start)
                time.sleep(0.2)
            except KeyboardInterrupt:
                break
        line.show(handle.status, vehicle.snapshot(), time.monotonic() - t_start, final=True)
    finally:
        if handle is not None:
            handle.stop()
        if dash is not None:
            stop_process(dash)
        if service is not None:
            service.close()
        if vehicle is not None:
            vehicle.stop()
    return code


def _die_with_parent() -> None:
    """In the child: get SIGTERM if graphmpc run dies (even by SIGKILL), so no page lingers."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass  # not Linux: the child then outlives a killed parent, as any daemon would


def _start_dashboard(connect: str, instance: str, port: int, secure: str | None = None):
    """The dashboard in its own process: its rendering must not share a GIL with the solver
    (the bridge's solves have a deadline of one control period)."""
    import subprocess
    import threading

    from service.processes import python_cli

    cmd = python_cli() + [
        "dashboard", "--connect", connect, "--instance", instance, "--port", str(port),
    ]  # fmt: skip
    if secure:
        cmd += ["--secure", secure]
    try:
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            text=True,
            start_new_session=True,  # Ctrl-C reaches only us; we stop it after landing
            preexec_fn=_die_with_parent,
        )
    except OSError as e:
        print(f"graphmpc run: dashboard not started: {e}", file=sys.stderr)
        return None

    def relay() -> None:
        # Pass on the line with the URL, drain the rest so the pipe never fills up.
        assert proc.stdout is not None
        announced = False
        for line in proc.stdout:
            if not announced and line.startswith("graphmpc dashboard: http"):
                announced = True
                print(f"graphmpc run: dashboard at {line.split(':', 1)[1].strip()}", flush=True)

    threading.Thread(target=relay, name="dashboard-relay", daemon=True).start()
    return proc
