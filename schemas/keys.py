"""Key expressions of the graphmpc Zenoh API (v1), shared by the service and the clients.

Every instance lives under `graphmpc/@v1/<instance>/`; the `@v1` chunk is a verbatim chunk, so
a wildcard (`graphmpc/*/...`) never matches across protocol versions by accident.
"""

from __future__ import annotations

import re

PREFIX = "graphmpc/@v1"
JSON = "application/json"

# Queryables.
SOLVE = "solve"
PROBLEM = "problem"  # an empty query reads the problem in force (nothing else)
# A ProblemSwap query: its own key so that Zenoh's access control can give it to operators only
# (the ACL sees key expressions and message kinds, never payloads).
SWAP = "problem/swap"
NEIGHBOURS = "neighbours"  # an empty query reads whom the instance hears (NeighbourReport)
# Subscribed by the service.
STATE = "state"
OBSTACLES = "obstacles"
# Published by the service.
PLAN = "plan"
ERROR = "error"  # ErrorReply for a bad put on state/obstacles (a put has nobody to reply to)
STATUS = "status"  # published by the MAVSDK bridge
SETPOINT = "setpoint"  # published by the MAVSDK bridge
# Liveliness token.
ALIVE = "alive"

SUFFIXES = frozenset(
    {SOLVE, PROBLEM, SWAP, NEIGHBOURS, STATE, OBSTACLES, PLAN, ERROR, STATUS, SETPOINT, ALIVE}
)

# An instance name is one key chunk without wildcards or verbatim markers.
INSTANCE_PATTERN = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_\-.]*$")


def key(instance: str, suffix: str) -> str:
    """`graphmpc/@v1/<instance>/<suffix>`."""
    return f"{PREFIX}/{instance}/{suffix}"


def instance_of(key_expr: str, suffix: str | None = None) -> str | None:
    """The concrete instance named by `graphmpc/@v1/<instance>/<suffix>`, else None.

    None also for keys whose instance chunk holds a wildcard (`*`, `**`, `$*`): such a query asks
    "whoever serves this", which no single service can answer with "unknown".
    """
    parts = str(key_expr).split("/")
    if len(parts) < 4 or f"{parts[0]}/{parts[1]}" != PREFIX:
        return None
    rest = "/".join(parts[3:])
    if rest not in SUFFIXES or (suffix is not None and rest != suffix):
        return None
    name = parts[2]
    return name if INSTANCE_PATTERN.match(name) else None


def valid_instance_name(name: str) -> bool:
    return bool(INSTANCE_PATTERN.match(name))
