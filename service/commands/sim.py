"""graphmpc sim: run the MAVLink quadrotor SIMULATOR alone (PX4-like, not PX4)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

HELP = (
    "run the simulated PX4-like MAVLink vehicle (a simulator, not PX4) for MAVSDK/QGC: the "
    "quadrotor, or a rover with a px4 velocity_body block"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--target",
        default="127.0.0.1:14540",
        help="HOST:PORT where MAVSDK listens (udpin://0.0.0.0:14540); default %(default)s",
    )
    p.add_argument(
        "--gcs",
        action="append",
        default=[],
        metavar="HOST:PORT",
        help="also send to this endpoint, e.g. QGroundControl at 127.0.0.1:14550 (repeatable)",
    )
    p.add_argument("--bind", default="127.0.0.1:0", help="local HOST:PORT (default: any port)")
    p.add_argument(
        "--problem",
        default="problems/circle.yaml",
        help="problem file giving mass, drag, hover thrust and the start position",
    )
    p.add_argument("--rate", type=float, default=250.0, help="physics rate, Hz (>= 200 advised)")
    p.add_argument("--airborne", action="store_true", help="start hovering, armed, in HOLD")
    p.add_argument(
        "--com-of-loss-t",
        type=float,
        default=1.0,
        help="s without offboard setpoints before the vehicle switches to HOLD (PX4 COM_OF_LOSS_T)",
    )
    p.add_argument("--wind", type=float, nargs=3, metavar=("E", "N", "U"), help="wind, m/s ENU")
    p.add_argument("--noise", type=float, default=0.0, help="process noise, m/s^2 std")
    p.add_argument(
        "--trace",
        metavar="FILE",
        help="write every physics step (time, step size, setpoint, position, tilt, mode) to FILE "
        "as JSON lines when the simulator stops (the last 2 minutes)",
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no once-a-second status line")


def main(args: argparse.Namespace) -> int:
    import logging

    from schemas.load import ProblemError, load_problem
    from service.sim.ground import GROUND_LABEL, GroundVehicle, flies_on_the_ground
    from service.sim.vehicle import SIM_LABEL, SimVehicle

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        problem = load_problem(args.problem)
    except ProblemError as e:
        print(e, file=sys.stderr)
        return 2
    vehicle: SimVehicle | GroundVehicle
    label = GROUND_LABEL if flies_on_the_ground(problem) else SIM_LABEL
    try:
        if flies_on_the_ground(problem):
            if args.trace or args.airborne:
                raise ValueError("--trace and --airborne are the quadrotor's; a rover has neither")
            vehicle = GroundVehicle(
                problem,
                target=args.target,
                extra_targets=args.gcs,
                bind=args.bind,
                com_of_loss_t=args.com_of_loss_t,
                wind=args.wind,
            )
        else:
            vehicle = SimVehicle.from_problem(
                problem,
                target=args.target,
                extra_targets=args.gcs,
                bind=args.bind,
                rate_hz=args.rate,
                airborne=args.airborne,
                com_of_loss_t=args.com_of_loss_t,
                wind=args.wind,
                noise_std=args.noise,
                trace_s=120.0 if args.trace else 0.0,
            )
    except ValueError as e:
        print(f"graphmpc sim: {e}", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    vehicle.start()
    print(f"{label}: udp port {vehicle.port}, sending to {args.target}", flush=True)
    elapsed = 0.0
    try:
        while not done.wait(1.0):
            elapsed += 1.0
            if not args.quiet:
                s = vehicle.snapshot()
                p = s["p"]
                slipped = f"  behind real time {s['slipped_s']:.2f} s" if s["slipped_s"] else ""
                print(
                    f"[sim] {s['mode']:<8} {'armed' if s['armed'] else 'disarmed':<8} "
                    f"p=({p[0]:+.2f}, {p[1]:+.2f}, {p[2]:+.2f}) m ENU  "
                    f"setpoints {vehicle.setpoint_rate(1.0):.0f}/s{slipped}",
                    flush=True,
                )
            if args.duration is not None and elapsed >= args.duration:
                break
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.stop()
    if args.trace and not _write_trace(vehicle, args.trace):
        return 1
    return 0


def _write_trace(vehicle: object, path: str) -> bool:
    import json

    try:
        with open(path, "w") as f:
            for row in vehicle.trace_records():  # type: ignore[attr-defined]
                f.write(json.dumps(row) + "\n")
    except OSError as e:
        print(f"graphmpc sim: cannot write the trace to {path}: {e.strerror}", file=sys.stderr)
        return False
    return True
