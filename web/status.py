"""The status panel: which instance and problem, how the solver and the bridge are doing, how the
dashboard itself keeps up; the instance selector and the pause button."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import viser

from schemas.messages import Plan, Setpoint, Status

WAITING = "(waiting for a service)"


@dataclass
class Snapshot:
    """Everything one status line is made of, gathered by the app for one frame."""

    instance: str | None
    problem: str | None
    plan: Plan | None
    status: Status | None
    setpoint: Setpoint | None
    plan_hz: float
    render_hz: float
    dropped: int
    paused: bool
    active: str
    error: str = ""
    fleet: str = ""  # the other vehicles' distances (web/fleet.py), empty without any


def _num(x: float | None, fmt: str) -> str:
    return "—" if x is None or not math.isfinite(x) else format(x, fmt)


def markdown(s: Snapshot) -> str:
    """Short lines of text: each fact has a fixed word before it, so a reader (or a test) can
    find it."""
    if s.instance is None:
        waiting = "**No instance yet.** Waiting for a graphmpc service on the network…"
        return waiting + (f"  \n⚠ {s.error}" if s.error else "")
    lines = [f"**instance** `{s.instance}` · **problem** `{s.problem or '…'}`"]
    p = s.plan
    if p is None:
        lines.append(
            "waiting for the first plan… (the scene shows the problem; plans come from every "
            "solve of the instance: `graphmpc run`, a state stream, a solve query, or "
            "`python -m web.loadgen`)"
        )
    else:
        state = "**PAUSED** · " if s.paused else ""
        lines.append(
            f"{state}**solver** {p.status} · seq {p.seq} · t {p.t:.2f} s"
            + (f" · defect {p.dynamics_defect:.1e}" if p.dynamics_defect is not None else "")
            + (f" · _{p.message}_" if p.message else "")
        )
        lines.append(
            f"solve {p.solve_ms:.2f} ms · iterations {p.iterations} · cost {_num(p.cost, '.4g')}"
        )
    lines.append(f"plans {s.plan_hz:.1f} Hz · drawn {s.render_hz:.1f} Hz · skipped {s.dropped}")
    st = s.status
    if st is None:
        lines.append("bridge: no status messages (solver only)")
    else:
        fs = f"**FAILSAFE {st.failsafe}**" if st.failsafe else "failsafe off"
        why = f" ({st.reason})" if st.reason else ""
        lines.append(f"bridge **{st.state}** · tick {st.tick_hz:.1f} Hz · {fs}{why}")
        extra = []
        if st.tracking_error_m is not None:
            extra.append(f"tracking error {st.tracking_error_m:.2f} m")
        if st.clearance_m is not None:
            extra.append(f"clearance {st.clearance_m:.2f} m")
        if st.constraint_violations:
            extra.append(f"constraint_violation plans flown {st.constraint_violations}")
        if st.max_dynamics_defect:
            extra.append(f"largest defect flown {st.max_dynamics_defect:.1e}")
        if extra:
            lines.append(" · ".join(extra))
    sp = s.setpoint
    if sp is not None:
        lines.append(f"setpoint ({sp.source}) {setpoint_text(sp)}")
    lines.append(f"active constraints: {s.active}")
    if s.fleet:
        lines.append(s.fleet)
    if p is not None and p.constraints:
        lines.append(hard_line(p))
    if s.error:
        lines.append(f"⚠ {s.error}")
    return "  \n".join(lines)


def setpoint_text(sp: Setpoint) -> str:
    """What was sent: body rates, or the attitude the bridge holds when its plan is too old."""
    if sp.kind == "attitude":
        angles = (sp.roll_deg or 0.0, sp.pitch_deg or 0.0, sp.yaw_deg or 0.0)
        body = "attitude {:.0f}/{:.0f}/{:.0f} °".format(*angles)
    else:
        body = (
            f"rates {sp.roll_rate_deg_s:.0f}/{sp.pitch_rate_deg_s:.0f}/{sp.yaw_rate_deg_s:.0f} °/s"
        )
    clipped = " · clipped to bounds" if sp.projected else ""
    return f"{body} · thrust {sp.thrust:.2f}{clipped}"


def hard_line(p: Plan) -> str:
    """The hard constraints (Solution.constraints): how many, how many violated, the worst."""
    violated = [c for c in p.constraints if c.violation > 0.0]
    line = f"hard constraints {len(p.constraints)} · violated {len(violated)}"
    if violated:
        w = max(violated, key=lambda c: c.violation)
        line += f" · worst {w.name} by {w.violation:.3g} (λ {w.multiplier:.3g})"
    else:
        lam = max(p.constraints, key=lambda c: c.multiplier)
        if lam.multiplier > 0.0:
            line += f" · largest λ {lam.multiplier:.3g} ({lam.name})"
        else:
            line += " · none active"
    return line


class StatusPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        on_instance: Callable[[str], None],
        on_pause: Callable[[bool], None],
    ):
        self.selector = server.gui.add_dropdown(
            "Instance", (WAITING,), hint="graphmpc services announcing themselves (liveliness)"
        )
        self.pause = server.gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
        self.text = server.gui.add_markdown(markdown(_blank()))
        self.paused = False
        self._options: tuple[str, ...] = (WAITING,)
        self._last = ""

        @self.selector.on_update
        def _(_: viser.GuiEvent) -> None:
            if self.selector.value != WAITING:
                on_instance(self.selector.value)

        @self.pause.on_click
        def _(_: viser.GuiEvent) -> None:
            self.paused = not self.paused
            self.pause.label = "Resume" if self.paused else "Pause"
            self.pause.icon = viser.Icon.PLAYER_PLAY if self.paused else viser.Icon.PLAYER_PAUSE
            on_pause(self.paused)

    def set_instances(self, names: list[str], current: str | None) -> None:
        options = tuple(names) if names else (WAITING,)
        if current is not None and current not in options:
            options = (*options, current)
        if options != self._options:
            self._options = options
            self.selector.options = options
        if current is not None and self.selector.value != current:
            self.selector.value = current

    def render(self, snapshot: Snapshot) -> None:
        text = markdown(snapshot)
        if text != self._last:
            self._last = text
            self.text.content = text


def _blank() -> Snapshot:
    return Snapshot(None, None, None, None, None, 0.0, 0.0, 0, False, "none")
