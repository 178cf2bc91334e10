"""graphmpc run [FILE]: the one-command demo on a SIMULATED vehicle, for any model.

Starts the graphmpc service with its Zenoh endpoint and the dashboard, and a simulated vehicle:
for a model PX4 flies (the quadrotor preset) the MAVLink simulator (a thread) and the MAVSDK
bridge (takeoff, offboard); for any other model the in-process vehicle (service.sim.inprocess:
the problem's own dynamics, solved by the same service). Prints one live status line; on Ctrl-C,
SIGTERM or --duration it lands the vehicle (or stops it) and shuts everything down, printing the
tracking error at the end.
"""

from __future__ import annotations

import argparse
import sys

from service.commands.bridge_flags import add_policy_arguments, policy_arguments

HELP = "demo: a simulated vehicle for FILE's model + service + (MAVSDK bridge) + dashboard"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "file",
        nargs="*",
        default=["problems/circle.yaml"],
        help="problem YAML (default problems/circle.yaml); several: a fleet, one simulated "
        "vehicle and service each, avoiding each other by their `neighbours:` (docs/fleet.md)",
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
    add_policy_arguments(p, failsafe="hold")
    p.add_argument(
        "--gcs",
        action="append",
        default=[],
        metavar="HOST:PORT",
        help="also send the vehicle's MAVLink here, e.g. QGroundControl at 127.0.0.1:14550",
    )
    p.add_argument("--sim-rate", type=float, default=250.0, help="simulator physics rate, Hz")
    p.add_argument(
        "--wind",
        type=float,
        nargs="+",
        metavar="W",
        help="wind or current, m/s ENU, one number per position dimension (any model with a "
        "position; see `graphmpc bench --help`)",
    )
    p.add_argument("--noise", type=float, default=0.0, help="process noise, m/s^2 std")
    fleet = p.add_argument_group("fleet (several files)")
    fleet.add_argument(
        "--no-neighbours",
        action="store_true",
        help="the vehicles do not hear each other's plans (same problems and kernels): the "
        "contrast to a fleet that does",
    )
    fleet.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="simulated seconds per wall second (default 1: real time)",
    )
    fleet.add_argument(
        "--summary", metavar="FILE", help="write the fleet's measured distances as JSON"
    )
    fleet.add_argument(
        "--mavlink",
        action="store_true",
        help="fly every vehicle as one vehicle is flown: its own MAVLink simulator and MAVSDK "
        "bridge in offboard, at real time (each file needs a PX4 path, docs/px4.md); default: "
        "in-process vehicles ticked in turn",
    )
    fleet.add_argument(
        "--routers",
        type=int,
        default=0,
        metavar="N",
        help="N `graphmpc router` processes joined to each other (machines), the vehicles' "
        "services their clients in turn (default 0: the services a mesh of peers)",
    )
    fleet.add_argument(
        "--processes",
        type=int,
        default=1,
        metavar="K",
        help="spread the in-process vehicles over K worker processes (real time; their services "
        "clients of the run's router, or of --routers N in turn): a process is one core's worth "
        "of vehicles, where one process ticks them all on one (default 1)",
    )
    one = p.add_argument_group("one vehicle of a fleet of processes (what --mavlink starts)")
    one.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="also connect the service to this Zenoh endpoint (repeatable), e.g. another "
        "vehicle's: its plans are heard by `neighbours:`",
    )
    one.add_argument(
        "--clock-file",
        metavar="PATH",
        help="plan time 0 shared with other runs on this machine: the first bridge in offboard "
        "writes its time here, the others start on it; --duration then counts plan time",
    )
    one.add_argument(
        "--start-file",
        metavar="PATH",
        help="fly together with other runs: once the simulator and service are up, write "
        "PATH.<instance>.ready, then wait until PATH exists before the bridge starts",
    )
    one.add_argument(
        "--join",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="(a worker of --processes) the vehicles' services are clients of these routers, "
        "vehicle i of router i mod N",
    )
    one.add_argument(
        "--traces",
        metavar="DIR",
        help="(a worker of --processes) write each vehicle's trace to DIR/<instance>.trace, as "
        "--trace does for one",
    )
    one.add_argument(
        "--trace",
        metavar="PATH",
        help="write the vehicle's true position every control period, and its counts at the "
        "end, as JSON lines",
    )
    p.add_argument(
        "--plant",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a model parameter in the simulated vehicle only, e.g. m=1.3 (repeatable)",
    )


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
    from pathlib import Path

    from schemas.load import ProblemError, parse_problem
    from schemas.session import DEFAULT_ENDPOINT
    from service.server import Service
    from service.sim.model_plant import parse_parameter

    files = [args.file] if isinstance(args.file, str) else list(args.file)
    if len(files) > 1 or args.traces:
        from service.fleet.run import fly_fleet

        return fly_fleet(args, files)
    fleet_only = ("summary", None), ("speed", 1.0), ("routers", 0), ("mavlink", False)
    fleet_only += (("processes", 1), ("join", []))
    if any(getattr(args, k, v) != v for k, v in fleet_only):
        print("graphmpc run: --speed, --summary, --routers, --processes, --join and --mavlink are "
              "for a fleet (several files; one flies over MAVLink as it can)",
              file=sys.stderr)  # fmt: skip
        return 2
    args.file = files[0]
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
    try:
        parameters = dict(parse_parameter(p) for p in args.plant)
        mavlink = _flies_over_mavlink(problem)
        if (args.clock_file or args.trace or args.start_file) and not mavlink:
            raise ValueError(
                f"--clock-file, --start-file and --trace are for a vehicle flown over MAVLink; "
                f"{problem.name} is flown in-process (a fleet of these: several files in one run)"
            )
        if mavlink and _on_the_ground(problem):
            _check_inprocess(problem, args, parameters, gcs=True)  # the same plant checks
        elif mavlink and _by_position(problem):
            if parameters:
                raise ValueError(
                    f"--plant: {problem.name} is flown by PX4's position controller on the "
                    "simulated quadrotor, not by its own model: there is no model parameter to "
                    "change in the plant (use --wind for a mismatch)"
                )
            if args.wind is not None and len(args.wind) != 3:
                raise ValueError("--wind: the simulated quadrotor needs 3 numbers (E N U)")
        elif mavlink:
            _preset_overrides(problem, parameters)  # validated before anything starts
            if args.wind is not None and len(args.wind) != 3:
                raise ValueError(f"--wind: model {problem.model.type} needs 3 numbers (E N U)")
        else:
            _check_inprocess(problem, args, parameters)
    except ValueError as e:
        print(f"graphmpc run: {e}", file=sys.stderr)
        return 2

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    name = problem.name
    listen = args.listen or (
        DEFAULT_ENDPOINT.replace("tcp/", "tls/", 1) if args.secure else DEFAULT_ENDPOINT
    )
    dash = service = None
    try:
        if not args.no_dashboard:
            # First, while this process has no threads yet (it forks); it retries until the
            # service is up.
            dash = _start_dashboard(listen, name, args.dashboard_port, args.secure)
        try:
            service = Service(
                [(name, problem, text)],
                listen=[listen],
                connect=args.connect,
                secure=args.secure,
            ).start()
        except Exception as e:  # noqa: BLE001 - zenoh reports a taken port as a generic error
            print(f"graphmpc run: cannot serve on {listen}: {e} (try --listen)", file=sys.stderr)
            return 2
        if args.no_neighbours:  # the same problem, deaf to the others (a fleet's contrast)
            service.instances[name].stop_neighbours()
        if mavlink:
            return _fly_mavlink(args, problem, service, listen, parameters, stop)
        return _fly_inprocess(args, problem, service, listen, parameters, stop)
    finally:
        if dash is not None:
            from service.processes import stop_process

            stop_process(dash)
        if service is not None:
            service.close()


def _flies_over_mavlink(problem) -> bool:  # noqa: ANN001 - a Problem
    """The bridge can fly the problem (its px4 mapping) and the MAVLink simulator's vehicle is
    the problem's own model (service.sim.vehicle.simulated_model)."""
    from service.bridge import px4_refusal
    from service.sim.vehicle import simulated_model

    if px4_refusal(problem) is not None:
        return False
    return simulated_model(problem) is not None or _on_the_ground(problem) or _by_position(problem)


def _by_position(problem) -> bool:  # noqa: ANN001 - a Problem
    """A velocity_ned / position_ned mapping: PX4's position controller flies it, so the
    simulated vehicle is the quadrotor (the problem's model is the planner's, not the plant)."""
    from schemas.px4 import mapping_for

    mapping = mapping_for(problem)
    return mapping is not None and mapping.setpoint in ("velocity_ned", "position_ned")


def _on_the_ground(problem) -> bool:  # noqa: ANN001 - a Problem
    from service.sim.ground import flies_on_the_ground

    return flies_on_the_ground(problem)


# The quadrotor model's expansion names its parameters m, g, D (schemas/model.py)
PRESET_PARAMETERS = {"m": "mass", "g": "gravity", "D": "drag"}


def _preset_overrides(problem, parameters: dict):  # noqa: ANN001, ANN202 - Problem -> model
    """The simulator's quadrotor model with --plant's overrides (by the expression names)."""
    from service.sim.vehicle import simulated_model

    model = simulated_model(problem)
    assert model is not None
    update = {}
    for name, value in parameters.items():
        if name not in PRESET_PARAMETERS:
            raise ValueError(
                f"--plant {name}: model {problem.name} has no parameter {name!r} "
                f"(its parameters: {', '.join(PRESET_PARAMETERS)})"
            )
        update[PRESET_PARAMETERS[name]] = value
    return type(model).model_validate(model.model_dump() | update)


def _check_inprocess(  # noqa: ANN001 - a Problem
    problem, args: argparse.Namespace, parameters: dict, gcs: bool = False
) -> None:
    """What the in-process vehicle (or the ground simulator's plant) cannot take, as a
    ValueError (before anything starts)."""
    from service.sim.model_plant import Plant

    if args.gcs and not gcs:
        raise ValueError(
            f"--gcs: model {problem.model.type} is flown in-process (no MAVLink to forward); "
            "QGroundControl needs a model the MAVLink simulator flies (the quadrotor, or a rover "
            "with a `px4: {setpoint: velocity_body}` block; docs/px4.md)"
        )
    Plant(problem, wind=args.wind, noise_std=args.noise, parameters=parameters)


def _fly_inprocess(args, problem, service, listen: str, parameters: dict, stop) -> int:  # noqa: ANN001
    import time

    from service.sim.inprocess import INPROCESS_LABEL, InProcessVehicle

    name = problem.name
    inst = service.instances[name]
    vehicle = InProcessVehicle(
        problem,
        inst.claim("sim"),  # network solves get their own solver, network state refused
        instance=name,
        rate_hz=args.rate,
        publish=service.publisher(name),
        plan_of=inst.plan,
        wind=args.wind,
        noise_std=args.noise,
        parameters=parameters,
    )
    print(
        f"graphmpc run: {INPROCESS_LABEL} for {name} (no PX4 mapping the MAVLink simulator "
        f"flies); service {name} on {listen}",
        flush=True,
    )
    line = StatusLine(sys.stdout)
    t_start = time.monotonic()
    code = 0
    vehicle.start()
    try:
        while not stop.wait(0.2):
            line.show(vehicle.status, vehicle.snapshot(), time.monotonic() - t_start)
            if args.duration is not None and vehicle.sim_time >= args.duration:
                break
            if not vehicle.running:
                code = 1
                break
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.stop()
    line.show(vehicle.status, vehicle.snapshot(), time.monotonic() - t_start, final=True)
    snap = vehicle.snapshot()
    error = _error_text(vehicle.tracking_error_m)
    line.note(
        f"stopped at t = {snap['sim_time']:.1f} s (simulated); {error}; "
        f"{snap['failures']} failed ticks, {snap['clipped']} clipped controls"
    )
    return code


def _error_text(err: float | None) -> str:
    return "no position reference" if err is None else f"tracking error {err:.2f} m"


def start_simulator(args, problem, parameters: dict, port: int):  # noqa: ANN001, ANN201
    """The MAVLink simulator that flies `problem` (the ground vehicle, the quadrotor under PX4's
    position loop, or the problem's own quadrotor), started, sending to udp `port`; and its
    label for the status line."""
    from service.sim.vehicle import SIM_LABEL, SimVehicle

    target = f"127.0.0.1:{port}"
    if _on_the_ground(problem):
        from service.sim.ground import GROUND_LABEL, GroundVehicle

        vehicle = GroundVehicle(
            problem, target=target, extra_targets=args.gcs, wind=args.wind, parameters=parameters
        )
        return vehicle.start(), GROUND_LABEL
    link = dict(target=target, extra_targets=args.gcs, rate_hz=args.sim_rate, wind=args.wind)
    if _by_position(problem):  # PX4's position loop on the quadrotor flies it
        from schemas.problem import QuadrotorModel

        position = problem.initial_state[problem.position or "p"]
        vehicle = SimVehicle(
            QuadrotorModel(type="quadrotor"), position=position, noise_std=args.noise, **link
        )
    else:  # the problem's own quadrotor
        model = _preset_overrides(problem, parameters)
        vehicle = SimVehicle.from_problem(problem, model=model, noise_std=args.noise, **link)
    return vehicle.start(), SIM_LABEL


def bridge_for(args, problem, claimed, port: int, publish, rate: float | None, origin=None):  # noqa: ANN001, ANN201
    """The MAVSDK bridge flying `claimed` = (solve, prepare), an instance's claimed solve and its
    preparation phase, on the simulator at udp `port`, in offboard from the start (`origin`: a
    fleet's shared plan time 0)."""
    from service.bridge import start_bridge

    solve, prepare = claimed
    return start_bridge(
        solve,
        problem,
        problem.name,
        f"udpin://127.0.0.1:{port}",
        offboard=True,
        rate_hz=rate,
        publish=publish,
        takeoff_altitude=None
        if _on_the_ground(problem)
        else float(problem.initial_state[problem.position or "p"][2]),
        **policy_arguments(args),
        prepare=prepare,  # the claimed solve's preparation phase, between ticks
        clock_origin=origin,
    )


def _fly_mavlink(args, problem, service, listen: str, parameters: dict, stop) -> int:  # noqa: ANN001
    import time

    from service.bridge.clock import FileClockOrigin
    from service.fleet.trace import Trace
    from service.processes import free_udp_port

    name = problem.name
    port = free_udp_port()
    vehicle = handle = None
    code = 0
    origin = FileClockOrigin(args.clock_file) if args.clock_file else None
    trace = Trace(args.trace, problem) if args.trace else None
    try:
        vehicle, label = start_simulator(args, problem, parameters, port)
        inst = service.instances[name]
        print(f"graphmpc run: {label} on udp {port}; service {name} on {listen}", flush=True)
        # network solves get their own solver, network state refused
        solve = inst.claim("bridge")
        if trace is not None:
            solve = trace.counting(solve)
        if args.start_file and not _started_together(args.start_file, name, stop):
            print(f"graphmpc run: {args.start_file} did not appear: not flying", file=sys.stderr)
            return 1
        publish = service.publisher(name)
        if trace is not None:
            publish = trace.publishing(publish, name)
        handle = bridge_for(args, problem, (solve, inst.prepare), port, publish, args.rate, origin)
        line = StatusLine(sys.stdout)
        t_start = time.monotonic()
        period = 1.0 / float(args.rate or problem.rate_hz())
        try:
            while not stop.wait(period if trace is not None else 0.2):
                now, snapshot = time.monotonic(), vehicle.snapshot()
                line.show(handle.status, snapshot, now - t_start)
                if trace is not None and origin is not None and origin.t0 is not None:
                    trace.sample(now - origin.t0, snapshot, handle.status)
                if args.duration is not None:
                    # a fleet's vehicles stop at one plan time; alone, after the wall time
                    since = t_start if origin is None else origin.t0
                    if since is not None and now - since >= args.duration:
                        break
                if not handle.running:
                    code = 1
                    break
        except KeyboardInterrupt:
            pass
        final_error, final_t = handle.status.tracking_error_m, handle.status.t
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
        line.note(
            f"stopped at t = {final_t:.1f} s (the plan clock, before landing); "
            f"{_error_text(final_error)}"
        )
        if trace is not None:
            trace.finish(vehicle.snapshot(), inst.neighbours)
    finally:
        if handle is not None:
            handle.stop()
        if vehicle is not None:
            vehicle.stop()
    return code


START_WAIT_S = 120.0  # how long a run of a fleet waits for the others to be up


def _started_together(path: str, name: str, stop) -> bool:  # noqa: ANN001 - threading.Event
    """Say this run is ready (PATH.<name>.ready) and wait until PATH exists (the fleet's start),
    or `stop`, or START_WAIT_S: True when the fleet started."""
    import time
    from pathlib import Path

    Path(f"{path}.{name}.ready").touch()
    end = time.monotonic() + START_WAIT_S
    while not Path(path).exists():
        if stop.wait(0.02) or time.monotonic() > end:
            return False
    return True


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
