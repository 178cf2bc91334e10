"""Factor names → what the dashboard needs to place and group them.

The catalogue names every factor `kind[qualifier…][step]` (`dynamics[3]`, `vcbf[ball][7]`,
`geofence[2][7]`, `terminal`); a user-named generic factor (`{type: inequality, name:
speed_limit}`) is `speed_limit[7]`. The dashboard is a Zenoh subscriber that may face any service,
so it reads structure from the names alone rather than importing the compiler. What a name cannot
say (that `speed_limit` is a one-sided inequality on u_k, or that a rover's CBF reads its speed
control) comes from the problem file when the service has sent it: `Names.of(problem)`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING

from schemas.factors import HINGE_KINDS

if TYPE_CHECKING:
    from schemas.problem import Problem

# One-sided (max(·, 0)) factors: a zero residual means the constraint is inactive, so "active" is
# simply residual > 0. The others are least-squares terms that are never exactly zero.
GENERIC_KINDS = ("expression", "inequality", "barrier")  # named by the user: `NAME[k]`

# Heatmap rows and legend entries appear in this order; unknown kinds follow alphabetically.
KIND_ORDER = (
    "initial",
    "prior",
    "dynamics",
    "reference",
    "terminal",
    "control_reference",
    "control_rate",
    "control_bounds",
    "cbf",
    "vcbf",
    "geofence",
    *GENERIC_KINDS,
)

_NAME = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\[\]]*\])*)$")
_BRACKET = re.compile(r"\[([^\[\]]*)\]")

Variable = tuple[str, int]  # ("x", k) for state x_k, ("u", k) for control u_k


@dataclass(frozen=True)
class FactorName:
    name: str
    kind: str  # the name's head: dynamics, vcbf, or a generic factor's own name (speed_limit)
    group: str  # kind plus qualifiers other than the step: one heatmap row (`vcbf[ball]`)
    step: int | None
    type: str = ""  # the factor type in the problem file (inequality for speed_limit); = kind
    reads: str | None = None  # "x", "u" or "xu" when the problem says; None: by convention

    def __post_init__(self) -> None:
        if not self.type:
            object.__setattr__(self, "type", self.kind)

    @property
    def hinge(self) -> bool:
        return self.type in HINGE_KINDS


@lru_cache(maxsize=4096)
def parse(name: str) -> FactorName:
    """`vcbf[ball][7]` → kind vcbf, group vcbf[ball], step 7; no trailing index, no step."""
    m = _NAME.match(name)
    if not m:
        return FactorName(name, name, name, None)
    kind = m.group(1)
    parts = _BRACKET.findall(m.group(2))
    step = None
    if parts and re.fullmatch(r"-?\d+", parts[-1]):
        step = int(parts.pop())
    group = kind + "".join(f"[{p}]" for p in parts)
    return FactorName(name, kind, group, step)


@dataclass(frozen=True)
class Kind:
    """What the problem file says about one factor kind."""

    type: str
    reads: str | None = None  # "x", "u", "xu"; None: by the catalogue's convention


@dataclass
class Names:
    """A parser that knows one problem's factor kinds (empty: names alone, as `parse`)."""

    kinds: dict[str, Kind] = field(default_factory=dict)
    _cache: dict[str, FactorName] = field(default_factory=dict, repr=False)

    def parse(self, name: str) -> FactorName:
        f = self._cache.get(name)
        if f is None:
            f = parse(name)
            k = self.kinds.get(f.kind)
            if k is not None:
                f = FactorName(f.name, f.kind, f.group, f.step, k.type, k.reads)
            if len(self._cache) < 65536:
                self._cache[name] = f
        return f

    @classmethod
    def of(cls, problem: Problem | None) -> Names:
        return cls(kinds_of(problem)) if problem is not None else cls()


def kinds_of(problem: Problem) -> dict[str, Kind]:
    """Per factor kind in the problem: its type and which variables of step k it reads. A CBF or
    geofence reads u_k when the position's velocity does (a rover's pose moves with its speed
    control); a generic factor reads what its expression names; a barrier's dh/dt also reads what
    the dynamics of the components in h read."""
    from schemas import expressions as ex

    controls, state = set(problem.controls), set(problem.state)
    dynamics = problem.expression_model.dynamics

    def names(source: object) -> set[str]:
        try:
            return ex.free_names(ex.parse(source))  # type: ignore[arg-type]
        except Exception:  # noqa: BLE001 - a name the dashboard cannot read is drawn on x_k
            return set()

    def reads(used: set[str]) -> str:
        on_u = bool(used & controls)
        return ("x" if used & state or not on_u else "") + ("u" if on_u else "")

    position_u = "xu" if problem.position_velocity_uses_controls() else "x"
    out: dict[str, Kind] = {"vcbf": Kind("vcbf", "xu")}
    for f in problem.factors:
        if f.type in ("cbf", "geofence"):
            out[f.type] = Kind(f.type, position_u)
        elif f.type in ("expression", "inequality"):
            used = names(f.residual if f.type == "expression" else f.expr)
            out[f.name] = Kind(f.type, reads(used))
        elif f.type == "barrier":
            used = names(f.h)
            for c in used & state:
                used = used | names(dynamics.get(c, "0"))
            out[f.name] = Kind("barrier", "x" + ("u" if used & controls else ""))
    return out


DEFAULT = Names()


def variables(f: FactorName, steps: int) -> list[Variable]:
    """The variables a factor connects, by the catalogue's convention (N = steps).

    dynamics[k] ties x_k, u_k, x_k+1; control_rate[k] ties u_k-1, u_k; the velocity-extended CBF
    (eq. 22) reads the thrust, so it ties x_k and u_k; the other barriers and reference terms are
    unary on x_k; control terms are unary on u_k; terminal is on x_N. A factor whose problem says
    what it reads (`f.reads`) ties x_k and/or u_k accordingly (no u_N: x_N alone).
    """
    k = f.step
    if k is None:
        return [("x", steps)] if f.kind == "terminal" else [("x", 0)]
    if f.type == "dynamics":
        return [("x", k), ("u", k), ("x", k + 1)] if k < steps else [("x", k)]
    if f.type == "control_rate":
        return [("u", k - 1), ("u", k)] if k >= 1 else [("u", k)]
    if f.type in ("control_bounds", "control_reference"):
        return [("u", min(k, steps - 1))]
    if f.reads is not None and "u" in f.reads and k < steps:
        return ([("x", k)] if "x" in f.reads else []) + [("u", k)]
    if f.reads is None and f.type == "vcbf" and k < steps:
        return [("x", k), ("u", k)]
    return [("x", min(k, steps))]


def kind_rank(kind: str) -> tuple[int, str]:
    return (KIND_ORDER.index(kind), kind) if kind in KIND_ORDER else (len(KIND_ORDER), kind)


def group_rank(group: str) -> tuple[int, str, str]:
    return (*kind_rank(parse(group).kind), group)
