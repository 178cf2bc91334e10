"""Factor names → what the dashboard needs to place and group them.

The catalogue names every factor `kind[qualifier…][step]` (`dynamics[3]`, `vcbf[ball][7]`,
`geofence[2][7]`, `terminal`). The dashboard is a Zenoh subscriber that may face any service, so it
reads structure from the names alone rather than importing the compiler.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

# One-sided (max(·, 0)) factors: a zero residual means the constraint is inactive, so "active" is
# simply residual > 0. The others are least-squares terms that are never exactly zero.
HINGE_KINDS = frozenset({"cbf", "vcbf", "geofence", "control_bounds"})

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
)

_NAME = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\[\]]*\])*)$")
_BRACKET = re.compile(r"\[([^\[\]]*)\]")

Variable = tuple[str, int]  # ("x", k) for state x_k, ("u", k) for control u_k


@dataclass(frozen=True)
class FactorName:
    name: str
    kind: str
    group: str  # kind plus qualifiers other than the step: one heatmap row (`vcbf[ball]`)
    step: int | None

    @property
    def hinge(self) -> bool:
        return self.kind in HINGE_KINDS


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


def variables(f: FactorName, steps: int) -> list[Variable]:
    """The variables a factor connects, by the catalogue's convention (N = steps).

    dynamics[k] ties x_k, u_k, x_k+1; control_rate[k] ties u_k-1, u_k; the velocity-extended CBF
    (eq. 22) reads the thrust, so it ties x_k and u_k; the other barriers and reference terms are
    unary on x_k; control terms are unary on u_k; terminal is on x_N.
    """
    k = f.step
    if k is None:
        return [("x", steps)] if f.kind == "terminal" else [("x", 0)]
    if f.kind == "dynamics":
        return [("x", k), ("u", k), ("x", k + 1)] if k < steps else [("x", k)]
    if f.kind == "control_rate":
        return [("u", k - 1), ("u", k)] if k >= 1 else [("u", k)]
    if f.kind in ("control_bounds", "control_reference"):
        return [("u", min(k, steps - 1))]
    if f.kind == "vcbf" and k < steps:
        return [("x", k), ("u", k)]
    return [("x", min(k, steps))]


def kind_rank(kind: str) -> tuple[int, str]:
    return (KIND_ORDER.index(kind), kind) if kind in KIND_ORDER else (len(KIND_ORDER), kind)


def group_rank(group: str) -> tuple[int, str, str]:
    return (*kind_rank(parse(group).kind), group)
