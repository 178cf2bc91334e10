"""One Runge-Kutta-Munthe-Kaas step (RKMK4), written once over its operations, for the symbolic
discretisation the solver holds (service/compiler/model.py, CasADi) and the numeric plant the
bench and the simulators fly (service/sim/model_plant.py, numpy):

    K1 = f(x, t),             K2 = dexp⁻¹(h/2 K1, f(x ⊞ h/2 K1, t + h/2)),
    K3 = dexp⁻¹(h/2 K2, f(x ⊞ h/2 K2, t + h/2)),  K4 = dexp⁻¹(h K3, f(x ⊞ h K3, t + h)),
    x ← x ⊞ h/6 (K1 + 2 K2 + 2 K3 + K4),    dexp⁻¹(Θ, ξ) = ξ + [Θ, ξ]/2 + [Θ, [Θ, ξ]]/12

per component of a state dict, f its tangent velocities, ⊞ the retraction and [·, ·] the group's
Lie bracket (None where the group is abelian: there dexp⁻¹ is the identity). dexp⁻¹ to the
bracket's second order is enough for order four on every group.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

Tangents = dict[str, Any]
Bracket = Callable[[Any, Any], Any]  # [a, b], or None for an abelian group


def dexpinv(bracket: Bracket, theta: Any, xi: Any) -> Any:
    """dexp⁻¹(Θ, ξ) = ξ + [Θ, ξ]/2 + [Θ, [Θ, ξ]]/12."""
    b = bracket(theta, xi)
    return xi if b is None else xi + 0.5 * b + bracket(theta, b) / 12


def step(
    f: Callable[[dict, Any], Tangents],
    retract: Callable[[dict, Tangents], dict],
    brackets: Mapping[str, Bracket],
    x: dict,
    t: Any,
    h: Any,
) -> dict:
    """x after one RKMK4 step of length h from time t: `f(x, t)` the tangent velocity of every
    component, `retract(x, δ)` = x ⊞ δ, `brackets` each non-abelian component's bracket."""

    def moved(k: Tangents, s: Any) -> dict:
        return retract(x, {c: s * v for c, v in k.items()})

    def pulled(k: Tangents, s: Any, xi: Tangents) -> Tangents:
        return {c: dexpinv(brackets[c], s * k[c], v) if c in brackets else v for c, v in xi.items()}

    k1 = f(x, t)
    k2 = pulled(k1, h / 2, f(moved(k1, h / 2), t + h / 2))
    k3 = pulled(k2, h / 2, f(moved(k2, h / 2), t + h / 2))
    k4 = pulled(k3, h, f(moved(k3, h), t + h))
    mean = {c: (k1[c] + 2 * k2[c] + 2 * k3[c] + k4[c]) / 6 for c in k1}
    return moved(mean, h)
