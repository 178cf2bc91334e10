"""MAVSDK bridge: PX4 telemetry -> solver state, first control -> offboard attitude-rate setpoint.

This is the only place where PX4's frames meet the solver's: telemetry arrives NED/FRD and is
converted to ENU/FLU (service.frames); the control goes back as FRD body rates in deg/s with the
thrust normalised 0..1 through the model's hover thrust, clipped into the control bounds.

One concern per module:

    setpoint.py   the edge math: control -> setpoint, bounds projection, the level attitude
    policy.py     the knobs (Policy) and the failsafes, light enough for the CLI flags
    machine.py    the failsafe/late-solve policy, pure (no asyncio, MAVSDK or sockets)
    records.py    telemetry, tick records, counters
    loop.py       the asyncio I/O loop feeding the machine and sending what it decides
    clock.py      the plan clock's fixed tick grid, and whether the next solve can be prepared
    subscribe.py  MAVSDK telemetry subscriptions
    guard.py      a thread outside the loop: levels the vehicle if the loop stalls
    worker.py     the solve thread (and its preparation of the next solve); MAVSDK log routing
    handle.py     start_bridge and BridgeHandle

Safety (docs/px4.md): MAVSDK re-sends the last setpoint at 20 Hz for as long as it lives, so
PX4's own offboard-loss failsafe never fires while this process runs; the bridge watches itself.
"""

import importlib

# Each name is imported from its module on first use (PEP 562): `graphmpc schema` and the other
# commands that only read the bridge's flags (service.bridge.machine) do not pay the 0.5 s of
# importing MAVSDK and the solver through handle.py and loop.py.
_HOMES = {
    "BridgeHandle": "handle",
    "start_bridge": "handle",
    "FAILSAFES": "policy",
    "Machine": "machine",
    "Policy": "policy",
    "BridgeStats": "records",
    "Telemetry": "records",
    "TickRecord": "records",
    "Edge": "setpoint",
    "attitude_rate_setpoint": "setpoint",
    "project_control": "setpoint",
    "px4_refusal": "setpoint",
    "thrust_to_normalised": "setpoint",
    "route_mavsdk_logs": "worker",
}


def __getattr__(name: str) -> object:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'service.bridge' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"service.bridge.{home}"), name)
    globals()[name] = value
    return value


__all__ = [
    "FAILSAFES",
    "BridgeHandle",
    "BridgeStats",
    "Edge",
    "Machine",
    "Policy",
    "Telemetry",
    "TickRecord",
    "attitude_rate_setpoint",
    "project_control",
    "px4_refusal",
    "route_mavsdk_logs",
    "start_bridge",
    "thrust_to_normalised",
]
