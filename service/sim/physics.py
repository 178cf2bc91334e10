"""Physics stepping of the simulated vehicle: a fixed step against the wall clock, ground contact,
and PX4's land and failure detectors.

The plant is only ever advanced by exactly one fixed step `dt`. When the simulator's thread
wakes late (CPU starvation), the steps it missed are caught up in bounded bursts
(`max_substeps` per wake-up, with the link served in between); a backlog beyond `max_lag_s` is
dropped, so a starved simulator runs slower than real time (and says so) instead of integrating
one long, blind interval with a stale setpoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from service.rotations import euler_to_matrix, matrix_to_euler, tilt_of
from service.sim.autopilot import yaw_of
from service.sim.plant import QuadrotorPlant
from service.sim.setpoints import Setpoint

HARD_CONTACT_SPEED = 3.0  # m/s at ground contact beyond which it is a crash, not a landing
HOP_S = 0.3  # s airborne that a landed vehicle may bounce without counting as a takeoff


class StepClock:
    """When the fixed steps of size dt are due, against a monotonic wall clock."""

    def __init__(
        self, dt: float, start: float, *, max_substeps: int = 10, max_lag_s: float = 0.1
    ) -> None:
        if not (dt > 0 and max_substeps >= 1 and max_lag_s >= dt):
            raise ValueError("need dt > 0, max_substeps >= 1 and max_lag_s >= dt")
        self.dt = float(dt)
        self.max_substeps = int(max_substeps)
        self.max_lag_s = float(max_lag_s)
        self.next_t = float(start)  # wall time the next step is due
        self.steps = 0
        self.slipped_s = 0.0  # wall time the simulation has fallen behind, in total
        self.slips = 0  # wake-ups that had to drop a backlog

    def due(self, now: float) -> int:
        """How many steps to integrate now: each exactly dt, at most max_substeps."""
        behind = now - self.next_t
        if behind < 0.0:
            return 0
        if behind > self.max_lag_s:
            # Starved: keep at most max_lag_s of backlog; the rest of the stall is not simulated.
            dropped = behind - self.max_lag_s
            self.next_t += dropped
            self.slipped_s += dropped
            self.slips += 1
        n = min(int((now - self.next_t) / self.dt) + 1, self.max_substeps)
        self.next_t += n * self.dt
        self.steps += n
        return n

    def lag(self, now: float) -> float:
        """Seconds of steps that are due but not yet integrated."""
        return max(0.0, now - self.next_t)

    def until_next(self, now: float) -> float:
        return max(0.0, self.next_t - now)


@dataclass
class Contact:
    """What one physics step did at the ground."""

    touchdown_speed: float | None = None  # m/s, when it touched down in this step
    liftoff: bool = False


def step_plant(
    plant: QuadrotorPlant, on_ground: bool, omega: np.ndarray, thrust_n: float, dt: float
) -> tuple[bool, Contact]:
    """Advance the plant one fixed step with ground contact; (on_ground after, what happened).

    On the ground the legs carry it: no penetration, no sliding, level, yaw kept; it lifts off
    only when the thrust's vertical part exceeds its weight.
    """
    contact = Contact()
    if on_ground:
        if thrust_n * float(plant.R[2, 2]) <= plant.mass * plant.gravity:
            rest_on_ground(plant)
            return True, contact
        contact.liftoff = True
    plant.step(omega, thrust_n, dt, substeps=1)
    if plant.p[2] <= 0.0:
        contact.touchdown_speed = float(np.linalg.norm(plant.v))
        rest_on_ground(plant)
        return True, contact
    return False, contact


def rest_on_ground(plant: QuadrotorPlant) -> None:
    plant.p[2] = 0.0
    plant.v[:] = 0.0
    plant.omega[:] = 0.0
    plant.R = euler_to_matrix(0.0, 0.0, yaw_of(plant.R))


class LandDetector:
    """PX4's land detector with auto-disarm: COM_DISARM_LAND s on the ground after a flight.

    Only a vehicle that has flown since arming is disarmed (an armed vehicle waiting on the pad
    for its takeoff is not); bounces shorter than HOP_S do not restart the count.
    """

    def __init__(self) -> None:
        self.flown = False
        self.ground_s = 0.0
        self.air_s = 0.0

    def reset(self) -> None:
        self.flown, self.ground_s, self.air_s = False, 0.0, 0.0

    def update(self, on_ground: bool, dt: float, disarm_after_s: float) -> bool:
        """Advance dt (simulated s); True when the vehicle should disarm now."""
        if on_ground:
            self.ground_s += dt
            self.air_s = 0.0
        else:
            self.air_s += dt
            if self.air_s > HOP_S:
                self.flown = True
                self.ground_s = 0.0
        return self.flown and disarm_after_s > 0 and self.ground_s >= disarm_after_s


class FailureDetector:
    """PX4's attitude failure detector: |roll| > FD_FAIL_R or |pitch| > FD_FAIL_P (degrees) for
    longer than FD_FAIL_R_TTRI / FD_FAIL_P_TTRI (s) is a failure; the vehicle then stops its
    motors (flight termination), since an upside-down multicopter under thrust only accelerates
    towards the ground."""

    def __init__(self) -> None:
        self.roll_s = 0.0
        self.pitch_s = 0.0

    def reset(self) -> None:
        self.roll_s = self.pitch_s = 0.0

    def update(self, R: np.ndarray, dt: float, limits: dict[str, float | int]) -> str | None:
        """Advance dt (simulated s); the failure's description once it has lasted, else None."""
        roll, pitch, _ = matrix_to_euler(R)
        roll_d, pitch_d = abs(math.degrees(roll)), abs(math.degrees(pitch))
        self.roll_s = self.roll_s + dt if roll_d > float(limits["FD_FAIL_R"]) else 0.0
        self.pitch_s = self.pitch_s + dt if pitch_d > float(limits["FD_FAIL_P"]) else 0.0
        if self.roll_s > float(limits["FD_FAIL_R_TTRI"]) + 1e-9:
            return f"roll {roll_d:.0f} deg > FD_FAIL_R {limits['FD_FAIL_R']} deg"
        if self.pitch_s > float(limits["FD_FAIL_P_TTRI"]) + 1e-9:
            return f"pitch {pitch_d:.0f} deg > FD_FAIL_P {limits['FD_FAIL_P']} deg"
        return None


TRACE_FIELDS = (
    "wall", "sim_time", "dt", "burst", "lag_s", "setpoint_kind", "omega_sp", "thrust_sp",
    "setpoint_received", "p", "v", "tilt_deg", "mode", "armed", "on_ground",
)  # fmt: skip


def trace_row(
    sim_time: float,
    dt: float,
    burst: int,
    lag: float,
    sp: Setpoint | None,
    plant: QuadrotorPlant,
    mode: str,
    armed: bool,
) -> tuple:
    """One step of the simulator's trace (TRACE_FIELDS without the trailing on_ground)."""
    return (
        time.monotonic(), sim_time, dt, burst, lag,
        None if sp is None else sp.kind,
        None if sp is None else sp.omega.tolist(),
        None if sp is None else sp.thrust,
        None if sp is None else sp.received,
        plant.p.tolist(), plant.v.tolist(), math.degrees(tilt_of(plant.R)), mode, armed,
    )  # fmt: skip
