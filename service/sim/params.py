"""The PX4 parameters the simulated vehicle honours, served over the MAVLink parameter protocol."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink


@dataclass
class Params:
    """The PX4 parameters this simulator honours (and answers PARAM requests with)."""

    values: dict[str, float | int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        defaults: dict[str, float | int] = {
            "COM_OF_LOSS_T": 1.0,  # s without setpoints before the offboard failsafe
            "COM_OBL_RC_ACT": 4,  # 4 = Hold (no RC here)
            "COM_DISARM_LAND": 2.0,  # s on the ground after landing before auto-disarm
            "FD_FAIL_R": 60,  # deg of roll beyond which the failure detector trips
            "FD_FAIL_P": 60,  # deg of pitch beyond which the failure detector trips
            "FD_FAIL_R_TTRI": 0.3,  # s the roll must exceed FD_FAIL_R to count as a failure
            "FD_FAIL_P_TTRI": 0.3,  # s the pitch must exceed FD_FAIL_P to count as a failure
            "MPC_THR_HOVER": 0.5,
            "MPC_LAND_SPEED": 0.7,
            "MPC_TKO_SPEED": 1.5,
            "MIS_TAKEOFF_ALT": 2.5,
            "NAV_DLL_ACT": 0,
            "NAV_RCL_ACT": 0,
            "COM_RC_IN_MODE": 4,  # no RC
            "SYS_HITL": 0,
            "SYS_AUTOSTART": 10016,
            "MAV_SYS_ID": 1,
        }
        for k, v in defaults.items():
            self.values.setdefault(k, v)

    def names(self) -> list[str]:
        return sorted(self.values)

    def mav_type(self, name: str) -> int:
        return (
            mavlink.MAV_PARAM_TYPE_INT32
            if isinstance(self.values[name], int)
            else mavlink.MAV_PARAM_TYPE_REAL32
        )

    def wire_value(self, name: str) -> float:
        # PX4 sends integers bytewise inside the float field (PARAM_ENCODE_BYTEWISE).
        v = self.values[name]
        if isinstance(v, int):
            return struct.unpack("<f", struct.pack("<i", v))[0]
        return float(v)

    def set_from_wire(self, name: str, value: float, mav_type: int) -> None:
        if name not in self.values:
            raise KeyError(name)
        if isinstance(self.values[name], int):
            if mav_type == mavlink.MAV_PARAM_TYPE_REAL32:
                self.values[name] = int(value)
            else:
                self.values[name] = struct.unpack("<i", struct.pack("<f", value))[0]
        else:
            self.values[name] = float(value)
