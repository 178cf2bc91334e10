"""The factor catalogue (ProblemInfo.catalogue) as the dashboard uses it.

The service tells, for every named factor, its kind, step, the variables it connects and whether
it is a hinge or a hard constraint (`schemas.messages.FactorInfo`); the dashboard draws the graph
and groups the residual table from that alone, never from the shape of a factor's name. The
drawn graph has one node per state x_k (standing for all its components) and one per control
vector u_k, so a factor's variables collapse onto those nodes here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from schemas.messages import FactorInfo, ProblemInfo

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
    "expression",
    "inequality",
    "barrier",
)

Variable = tuple[str, int]  # ("x", k) for state x_k, ("u", k) for control u_k


@dataclass(frozen=True)
class Factor:
    """One catalogue entry, with its variables as graph nodes."""

    name: str
    kind: str  # dynamics, vcbf, or a generic factor's own name (speed_limit)
    group: str  # one heatmap row: vcbf[ball], geofence[2]
    step: int
    variables: tuple[Variable, ...]
    hinge: bool = False  # one-sided: zero residual means inactive
    hard: bool = False  # enforced by the augmented Lagrangian

    @classmethod
    def of(cls, info: FactorInfo, controls: dict[str, int] | set[str]) -> Factor:
        nodes: list[Variable] = []
        for v in info.variables:
            node = ("u" if v.component in controls else "x", v.step)
            if node not in nodes:
                nodes.append(node)
        return cls(
            info.name,
            info.kind,
            info.group or info.name,
            info.step,
            tuple(nodes),
            info.hinge,
            info.hard,
        )


@dataclass
class Catalogue:
    """A problem's factors by name (empty until the service has answered)."""

    factors: dict[str, Factor] = field(default_factory=dict)
    id: str = ""
    plane_of: dict[str, int] = field(default_factory=dict)  # geofence group -> plane index

    @classmethod
    def of(cls, info: ProblemInfo | None) -> Catalogue:
        if info is None:
            return cls()
        factors = {f.name: Factor.of(f, info.controls) for f in info.catalogue}
        # The compiler enumerates a geofence's planes in the file's order, so the i-th
        # geofence group of the catalogue is plane i.
        planes: dict[str, int] = {}
        for f in factors.values():
            if f.kind == "geofence" and f.group not in planes:
                planes[f.group] = len(planes)
        return cls(factors, info.catalogue_id, planes)

    def __len__(self) -> int:
        return len(self.factors)

    def get(self, name: str) -> Factor | None:
        return self.factors.get(name)

    def knows(self, names: object) -> bool:
        """Whether every one of these residual names is in the catalogue."""
        return all(n in self.factors for n in names)  # type: ignore[attr-defined]


def kind_rank(kind: str) -> tuple[int, str]:
    return (KIND_ORDER.index(kind), kind) if kind in KIND_ORDER else (len(KIND_ORDER), kind)
