"""Obstacle motion (the truth a simulator plays) and the solver's prediction over the horizon.

Within the horizon the solver predicts each obstacle with a constant-velocity model from its
current position and velocity, as the paper does for its moving-obstacle scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.messages import ObstacleUpdate
from schemas.problem import ConstantVelocityMotion, EllipticalMotion, Obstacle
from service.errors import InputError


class EllipsePath:
    """Uniform-speed motion along an ellipse: arc length tabulated once, inverted per query."""

    def __init__(self, motion: EllipticalMotion, samples: int = 2048):
        self.a, self.b = motion.semi_axes
        self.speed = motion.speed
        phi = np.linspace(0.0, 2.0 * math.pi, samples + 1)
        ds = np.hypot(self.a * np.sin(phi), self.b * np.cos(phi))
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(phi))])
        self.phi, self.arc, self.perimeter = phi, arc, float(arc[-1])
        self.s0 = float(np.interp(motion.phase % (2 * math.pi), phi, arc))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = (self.s0 + self.speed * t) % self.perimeter
        ph = float(np.interp(s, self.arc, self.phi))
        pos = np.array([self.a * math.cos(ph), self.b * math.sin(ph), 0.0])
        tangent = np.array([-self.a * math.sin(ph), self.b * math.cos(ph), 0.0])
        return pos, self.speed * tangent / np.linalg.norm(tangent)


def obstacle_truth(obstacle: Obstacle, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the problem file says the obstacle is at time t, and its velocity."""
    c = np.array(obstacle.center, float)
    m = obstacle.motion
    if isinstance(m, ConstantVelocityMotion):
        v = np.array(m.velocity, float)
        return c + v * t, v
    if isinstance(m, EllipticalMotion):
        pos, vel = EllipsePath(m).at(t)
        return c + pos[: c.size], vel[: c.size]
    return c, np.zeros(c.size)


@dataclass
class TrackedObstacle:
    spec: Obstacle
    radius: float
    measured: tuple[np.ndarray, np.ndarray] | None = None  # latest update: position, velocity
    path: EllipsePath | None = None

    def now(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self.measured is not None:
            return self.measured
        m = self.spec.motion
        if isinstance(m, EllipticalMotion):
            if self.path is None:
                self.path = EllipsePath(m)
            pos, vel = self.path.at(t)
            c = np.array(self.spec.center, float)
            return c + pos[: c.size], vel[: c.size]
        return obstacle_truth(self.spec, t)


class ObstacleField:
    """The obstacles a solver knows: file motion until a measurement arrives, then updates."""

    def __init__(self, obstacles: list[Obstacle]):
        self.tracks = {o.name: TrackedObstacle(o, o.radius) for o in obstacles}

    def names(self) -> list[str]:
        return list(self.tracks)

    def apply(self, updates: list[ObstacleUpdate], path: str = "obstacles") -> None:
        for i, u in enumerate(updates):
            if u.name not in self.tracks:
                known = ", ".join(self.tracks) or "none"
                raise InputError(
                    "unknown_obstacle",
                    f"unknown obstacle {u.name!r} (known: {known})",
                    f"{path}[{i}].name",
                )
            d = len(self.tracks[u.name].spec.center)
            if len(u.position) != d or (u.velocity is not None and len(u.velocity) != d):
                raise InputError(
                    "invalid_request",
                    f"obstacle {u.name!r} is {d}-D: position and velocity need {d} numbers",
                    f"{path}[{i}].position",
                )
        for u in updates:
            tr = self.tracks[u.name]
            vel = np.zeros(len(u.position)) if u.velocity is None else np.array(u.velocity, float)
            tr.measured = (np.array(u.position, float), vel)
            if u.radius is not None:
                tr.radius = u.radius

    def predict(self, t: float, dt: float, count: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per obstacle: positions (count, 3) and velocities (count, 3) at t + k dt."""
        out = {}
        ks = np.arange(count)[:, None] * dt
        for name, tr in self.tracks.items():
            p, v = tr.now(t)
            out[name] = (p[None, :] + ks * v[None, :], np.repeat(v[None, :], count, axis=0))
        return out
