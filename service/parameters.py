"""The per-tick data a compiled program's kernel reads from its parameter buffers: per-step
times and reference context, the obstacles' predicted centres and velocities, the neighbour
slots (a fleet's plans, service/fleet), x_0 and the reference and control-reference targets of
the prior families. Written in place, once per tick (the graph's structure never changes)."""

from __future__ import annotations

import numpy as np

from schemas.problem import Problem
from service.compiler.program import Program
from service.reference import ReferenceTrajectory


def set_times(prog: Program, problem: Problem, reference: ReferenceTrajectory, t: float) -> None:
    """Per-step times and the reference context the compiled families read."""
    dt = problem.horizon.dt
    context = None
    for fam, buf in zip(prog.families, prog.params, strict=True):
        if fam.param_kind == "time":
            buf[fam.layout["t"]] = t + np.asarray(fam.steps, dtype=float) * dt
        elif fam.param_kind == "context":
            if context is None:
                context = reference.context(t, dt, problem.horizon.steps + 1)
            for name, value in context.items():
                buf[fam.layout[name]] = value[..., fam.steps.start : fam.steps.stop]


def set_obstacles(prog: Program, predicted: dict, radii: dict) -> None:
    """Each obstacle family's per-step centre, velocity and safe distance (radius + margin);
    `predicted`: name -> (positions, velocities), (N+1) x d each, d the problem's position
    dimension."""
    for fam, buf in zip(prog.families, prog.params, strict=True):
        if fam.param_kind != "obstacles":
            continue
        for name, margin in zip(fam.obstacles, fam.margins, strict=True):
            pos, vel = predicted[name]
            where = (fam.layout, f"obstacle.{name}")
            _write_obstacle(buf, where, fam.steps, pos, vel, radii[name] + margin)


def set_neighbours(prog: Program, windows: list, d: int) -> None:
    """The neighbour slots (`neighbours:`, service/fleet): per slot None (off) or (positions,
    velocities, safe distances), (N+1) x d, (N+1) x d and N+1, at this horizon's step times."""
    for fam, buf in zip(prog.families, prog.params, strict=True):
        if fam.param_kind != "neighbours":
            continue
        if len(windows) != fam.rows:
            raise ValueError(f"{fam.rows} neighbour slots, {len(windows)} windows given")
        L = fam.layout
        for i, window in enumerate(windows):
            on = L[f"neighbour.{i}.on"]
            if window is None:
                for part in ("centre", "velocity", "safe", "on"):
                    buf[L[f"neighbour.{i}.{part}"]] = 0.0  # off: the row is exactly zero
                continue
            pos, vel, safe = window
            if pos.shape[1] != d or vel.shape[1] != d:
                raise ValueError(f"neighbour window {i}: positions and velocities need {d} columns")
            _write_obstacle(buf, (L, f"neighbour.{i}"), fam.steps, pos, vel, safe)
            buf[on] = 1.0


def _write_obstacle(buf: np.ndarray, where: tuple, steps: range, pos, vel, safe) -> None:
    """One moving obstacle's slots (`where`: the family's layout and the slots' prefix, see
    constraints.moving_obstacle) at the family's steps; `safe` a number or one per step 0..N."""
    layout, prefix = where
    a, b = steps.start, steps.stop
    buf[layout[f"{prefix}.centre"]] = pos[a:b].T
    buf[layout[f"{prefix}.velocity"]] = vel[a:b].T
    buf[layout[f"{prefix}.safe"]] = safe if np.ndim(safe) == 0 else np.asarray(safe)[a:b]


def set_targets(
    prog: Program,
    manifolds: dict,
    x0: dict,
    ref_states: dict[str, np.ndarray] | None,
    ref_controls: np.ndarray | None,
) -> None:
    """x_0, the reference and the control reference into the prior families' parameters;
    `ref_states` None: x_0 only (the feedback phase of a prepared tick). The reference is one
    stack of points per component (`ReferenceTrajectory.window_arrays`), the controls N x m
    (`controls_array`)."""
    for fam, buf in zip(prog.families, prog.params, strict=True):
        if fam.param_kind == "controls" and ref_controls is not None:
            buf[fam.layout["u_ref"]] = np.asarray(ref_controls, dtype=float).T
        elif fam.param_kind == "targets":
            if fam.kind != "initial" and ref_states is None:
                continue
            for c in fam.targets:
                m, rows = manifolds[c], fam.layout[f"target.{c}"]
                if fam.kind == "initial":
                    buf[rows, 0] = m.to_data(x0[c])
                else:
                    assert ref_states is not None
                    steps = fam.steps
                    buf[rows] = m.to_data_many(ref_states[c][steps.start : steps.stop])
