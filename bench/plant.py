"""The bench's plant: the problem's own continuous dynamics on the manifold (RKMK4), with
parameter mismatch, actuator clipping and disturbances. It lives in service/sim/model_plant.py,
which the simulator's in-process vehicle drives too."""

from service.sim.model_plant import (
    DEFAULT_SUBSTEPS,
    ContinuousDynamics,
    Plant,
    parse_parameter,
    position_of,
    rate_controls,
)

__all__ = [
    "DEFAULT_SUBSTEPS",
    "ContinuousDynamics",
    "Plant",
    "parse_parameter",
    "position_of",
    "rate_controls",
]
