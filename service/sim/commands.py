"""MAVLink in: commands, mode requests, parameters, time sync and setpoints, as PX4 answers them.

COMMAND_LONG / COMMAND_INT get a COMMAND_ACK (UNSUPPORTED for what the simulator does not do);
PX4's parameter protocol is served from `Params` (integers bytewise); setpoints are decoded by
`service.sim.setpoints` and handed to the vehicle. Every handler runs under the vehicle's lock.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink

from service.sim.autopilot import px4_mode_name
from service.sim.encode import Encoder
from service.sim.link import UdpLink
from service.sim.params import Params
from service.sim.setpoints import Setpoint, decode_attitude_target, decode_position_target


class Modes(Protocol):
    """Arming and mode requests (service.sim.modes.ModeMachine, service.sim.ground's)."""

    def request_mode(
        self, mode: str | None, source: str, sp: Setpoint | None, now: float
    ) -> int: ...
    def request_arm(self, arm: bool, force: bool) -> int: ...


class Vehicle(Protocol):
    """What the handler needs of the vehicle (service.sim.vehicle.SimVehicle is one): declared
    here, so this module does not import the vehicle that imports it."""

    lock: threading.RLock
    sysid: int
    modes: Modes
    link: UdpLink
    encoder: Encoder
    params: Params
    setpoint: Setpoint | None
    unknown_messages: collections.Counter[str]

    def accept_setpoint(self, sp: Setpoint, content: tuple) -> None: ...
    def on_armed(self) -> None: ...
    def event(self, text: str, severity: int = ...) -> None: ...
    def send_heartbeat(self) -> None: ...
    def send_fast_telemetry(self) -> None: ...
    def send_slow_telemetry(self) -> None: ...


log = logging.getLogger("graphmpc.sim")

FORCE_DISARM_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that PX4 accepts in air
IGNORED = ("HEARTBEAT", "BAD_DATA", "SYSTEM_TIME", "PING", "MANUAL_CONTROL")


def _int(x: float) -> int:
    """A command's integer parameter; MAVSDK sends NaN for the ones it leaves unset."""
    return int(x) if math.isfinite(x) else 0


class MessageHandler:
    """Dispatches each received MAVLink message to what the vehicle does with it."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.v = vehicle

    def _for_me(self, msg: mavlink.MAVLink_message) -> bool:
        tgt = getattr(msg, "target_system", 0)
        comp = getattr(msg, "target_component", 0)
        return tgt in (0, self.v.sysid) and comp in (0, 1)

    def handle(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind in IGNORED or not self._for_me(msg):
            return
        v = self.v
        now = time.monotonic()
        with v.lock:
            if kind == "SET_ATTITUDE_TARGET":
                decoded = decode_attitude_target(msg, now)
                if decoded is not None:
                    v.accept_setpoint(*decoded)
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                decoded = decode_position_target(msg, now)
                if decoded is not None:
                    v.accept_setpoint(*decoded)
            elif kind in ("COMMAND_LONG", "COMMAND_INT"):
                self._command(msg)
            elif kind == "SET_MODE":
                main = (msg.custom_mode >> 16) & 0xFF
                sub = (msg.custom_mode >> 24) & 0xFF
                v.modes.request_mode(px4_mode_name(main, sub), "SET_MODE", v.setpoint, now)
            elif kind == "TIMESYNC":
                if msg.tc1 == 0:
                    v.link.send(v.link.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
            elif kind == "PARAM_REQUEST_LIST":
                for name in v.params.names():
                    v.encoder.param_value(v.params, name)
            elif kind == "PARAM_REQUEST_READ":
                self._param_read(msg)
            elif kind == "PARAM_SET":
                self._param_set(msg)
            else:
                v.unknown_messages[kind] += 1
                if v.unknown_messages[kind] == 1:
                    log.info("sim: ignoring %s", kind)

    # ---------------------------------------------------------------------------- params

    def _param_read(self, msg: mavlink.MAVLink_message) -> None:
        params = self.v.params
        names = params.names()
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self.v.encoder.param_value(params, names[msg.param_index])
            return
        if name in params.values:
            self.v.encoder.param_value(params, name)
        # PX4 stays silent on unknown names; the requester times out.

    def _param_set(self, msg: mavlink.MAVLink_message) -> None:
        params = self.v.params
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        try:
            params.set_from_wire(name, msg.param_value, msg.param_type)
        except KeyError:
            log.info("sim: PARAM_SET of unknown %s ignored", name)
            return
        self.v.event(f"param {name} = {params.values[name]}")
        self.v.encoder.param_value(params, name)

    # --------------------------------------------------------------------------- commands

    def _command(self, msg: mavlink.MAVLink_message) -> None:
        v, enc = self.v, self.v.encoder
        cmd = msg.command
        p1, p2, p3 = msg.param1, msg.param2, msg.param3
        now = time.monotonic()
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = math.isfinite(p2) and round(p2) == FORCE_DISARM_MAGIC
            result = v.modes.request_arm(p1 >= 0.5, force)
            if result == mavlink.MAV_RESULT_ACCEPTED and p1 >= 0.5:
                v.on_armed()
            enc.ack(msg, cmd, result)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not _int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                enc.ack(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)
                return
            mode = px4_mode_name(_int(p2), _int(p3))
            enc.ack(msg, cmd, v.modes.request_mode(mode, "DO_SET_MODE", v.setpoint, now))
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            if math.isfinite(msg.param7) and msg.param7 > enc.home[2]:
                v.params.values["MIS_TAKEOFF_ALT"] = float(msg.param7 - enc.home[2])
            enc.ack(msg, cmd, v.modes.request_mode("TAKEOFF", "NAV_TAKEOFF", v.setpoint, now))
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            enc.ack(msg, cmd, v.modes.request_mode("LAND", "NAV_LAND", v.setpoint, now))
        elif cmd in (
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ):
            wanted = _int(p1) if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE else 148
            senders = {
                mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: enc.autopilot_version,
                mavlink.MAVLINK_MSG_ID_HOME_POSITION: enc.home_position,
                mavlink.MAVLINK_MSG_ID_HEARTBEAT: v.send_heartbeat,
                mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: v.send_slow_telemetry,
                mavlink.MAVLINK_MSG_ID_SYS_STATUS: v.send_slow_telemetry,
                mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: v.send_slow_telemetry,
                mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: v.send_fast_telemetry,
                mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: v.send_fast_telemetry,
                mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: v.send_fast_telemetry,
            }
            send = senders.get(wanted)
            ok = mavlink.MAV_RESULT_ACCEPTED if send else mavlink.MAV_RESULT_UNSUPPORTED
            enc.ack(msg, cmd, ok)
            if send:
                send()
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            enc.ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            enc.home_position()
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            # Streams run at fixed rates (50 Hz / 5 Hz); accepting keeps MAVSDK happy.
            enc.ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
        else:
            key = f"COMMAND {cmd}"
            v.unknown_messages[key] += 1
            if v.unknown_messages[key] == 1:
                log.info("sim: unsupported command %s", cmd)
            enc.ack(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)
