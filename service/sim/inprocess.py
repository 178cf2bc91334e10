"""A simulated vehicle for a model PX4 does not fly: its own dynamics, driven in this process.

`graphmpc run` flies a problem without a PX4 mapping (a car with a steering-angle state, a
cart-pole) here instead of over MAVLink: every control period it reads the plant's state, asks
the service's solver (the claimed solve, as the MAVSDK bridge does), holds the plan's first
control for one period on the plant (service.sim.model_plant: the problem's own dynamics, with
the plant-only parameter overrides, disturbance and actuator clipping) and publishes the plan
and a Status for the dashboard.

Simulated time is the tick count times the period: a solve slower than the period slows the
simulation down (counted as `late`) instead of flying a stale control for longer.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
import pydantic

from schemas.messages import USABLE_STATUSES, Plan, SolveReply, SolveRequest, Status
from schemas.problem import Problem
from service.manifolds import manifold
from service.sim.model_plant import Plant, position_of

log = logging.getLogger("graphmpc.sim")

INPROCESS_LABEL = "graphmpc in-process SIMULATOR (the problem's own dynamics, no MAVLink)"
Publish = Callable[[str, pydantic.BaseModel], None]


def position_error(problem: Problem, x: dict[str, np.ndarray], sol: SolveReply) -> float | None:
    """|position - the plan's reference position at its first step|, None without one."""
    pos = problem.position
    if pos is None or not sol.reference or pos not in sol.reference[0]:
        return None
    ref = {pos: manifold(problem.state[pos]).codec.decode(sol.reference[0][pos])}
    p, r = position_of(problem, x), position_of(problem, ref)
    return float(np.linalg.norm(p - r))  # type: ignore[operator]


def nearest_clearance(problem: Problem, x: dict[str, np.ndarray], sol: SolveReply) -> float | None:
    """Distance from the position to the nearest obstacle surface the plan saw (cylinders in
    3-D by their horizontal distance)."""
    p = position_of(problem, x)
    if p is None:
        return None
    best = None
    for ob in sol.obstacles:
        d = p - np.asarray(ob.positions[0], dtype=float)[: p.size]
        if ob.shape == "cylinder" and d.size == 3:
            d = d[:2]
        gap = float(np.linalg.norm(d)) - ob.radius
        best = gap if best is None else min(best, gap)
    return best


class InProcessVehicle:
    """start() flies the plant in a thread at the control rate; stop() ends it."""

    def __init__(
        self,
        problem: Problem,
        solve: Callable[[SolveRequest], SolveReply],
        *,
        instance: str,
        rate_hz: float | None = None,
        publish: Publish | None = None,
        plan_of: Callable[[SolveReply, int], Plan] | None = None,
        wind: Sequence[float] | None = None,
        noise_std: float = 0.0,
        parameters: dict[str, object] | None = None,
        seed: int = 0,
    ) -> None:
        rate = float(rate_hz or problem.rate_hz())
        if not 0 < rate <= 1000:
            raise ValueError(f"rate must be in (0, 1000] Hz, got {rate}")
        self.problem, self.solve, self.instance = problem, solve, instance
        self.period = 1.0 / rate
        self.plant = Plant(
            problem, wind=wind, noise_std=noise_std, parameters=parameters, seed=seed
        )
        self._publish, self._plan_of = publish, plan_of
        self.lock = threading.Lock()
        self.sim_time = 0.0
        self.ticks = self.solves_ok = self.failures = self.late = 0
        self.u_last: np.ndarray | None = None
        self.status = Status(instance=instance, t=0.0, state="starting")
        self.tracking_error_m: float | None = None
        self._tick_walls: list[float] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------------- lifecycle
    def start(self) -> InProcessVehicle:
        self._thread = threading.Thread(target=self._run, name="graphmpc-sim-inproc", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        self._put("status", self._status("stopped", "stopped"))

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def snapshot(self) -> dict[str, object]:
        """What a status line or test wants: mode, time, position, counters."""
        with self.lock:
            p = self.plant.position()
            return {
                "mode": "INPROC",
                "armed": True,
                "on_ground": True,  # nothing to land: it stops where it is
                "p": None if p is None else p.tolist(),
                "state": self.plant.state(),
                "sim_time": self.sim_time,
                "ticks": self.ticks,
                "failures": self.failures,
                "late": self.late,
                "clipped": self.plant.clipped,
            }

    # ---------------------------------------------------------------------------- loop
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._tick()
            next_t += self.period
            now = time.monotonic()
            if now > next_t:
                self.late += 1
                next_t = now  # behind: simulated time slows, no burst of catch-up ticks
            elif self._stop.wait(next_t - now):
                break

    def tick(self) -> None:
        """One control period, for a caller that owns the clock instead of start()'s thread (a
        fleet ticks its vehicles in step, service/fleet/run.py)."""
        self._tick()

    def _tick(self) -> None:
        problem, plant = self.problem, self.plant
        with self.lock:
            t, state = self.sim_time, plant.state()
        reply: SolveReply | None = None
        reason = ""
        try:
            reply = self.solve(SolveRequest(state=state, t=t))
        except Exception as e:  # noqa: BLE001 - a bad solve is a failed tick, not a crash
            reason = f"solve failed: {e}"
        u = None
        if reply is not None and reply.status in USABLE_STATUSES and reply.controls:
            u = np.concatenate([np.ravel(reply.controls[0][c]) for c in problem.controls])
            if not np.all(np.isfinite(u)):
                u, reason = None, "the plan's control is not finite"
        elif reply is not None:
            reason = f"solve {reply.status}: holding the last control"
        if u is None:
            self.failures += 1
            u = self.u_last if self.u_last is not None else _neutral(problem)
        with self.lock:
            plant.step(u, self.period)
            self.sim_time += self.period
            self.ticks += 1
            x = dict(plant.x)
        self.u_last = u
        now = time.monotonic()
        self._tick_walls = [w for w in self._tick_walls if now - w < 1.0] + [now]
        if reply is not None and not reason:
            self.solves_ok += 1
            self.tracking_error_m = position_error(problem, x, reply)
            clearance = nearest_clearance(problem, x, reply)
            self.status = self._status(
                "offboard", "", solve_ms=reply.solve_ms, clearance_m=clearance
            )
            if self._plan_of is not None:
                self._put("plan", self._plan_of(reply, self.solves_ok))
        else:
            if reason:
                log.warning("sim: %s", reason)
            self.status = self._status("offboard", reason)
        self._put("status", self.status)

    def _status(self, state: str, reason: str, **kw: object) -> Status:
        kw.setdefault("solve_ms", self.status.solve_ms)
        kw.setdefault("clearance_m", self.status.clearance_m)
        return Status(
            instance=self.instance,
            t=self.sim_time,
            state=state,  # type: ignore[arg-type]
            reason=reason,
            tick_hz=float(len(self._tick_walls)),
            tracking_error_m=self.tracking_error_m,
            projected=self.plant.clipped,
            deadline_misses=self.late,
            **kw,  # type: ignore[arg-type]
        )

    def _put(self, suffix: str, msg: pydantic.BaseModel) -> None:
        if self._publish is None:
            return
        try:
            self._publish(suffix, msg)
        except Exception:  # noqa: BLE001 - a dashboard hiccup must not stop the vehicle
            log.exception("sim: publish %s failed", suffix)


def _neutral(problem: Problem) -> np.ndarray:
    """Before any plan: each control's reference if it has one, else zero, inside its bounds."""
    out = []
    for c in problem.controls.values():
        ref = getattr(c, "reference", None)
        out.append(np.asarray(ref if ref is not None else [0.0] * c.dim, dtype=float))
    lo, hi = problem.control_box()
    return np.clip(np.concatenate(out), lo, hi)
