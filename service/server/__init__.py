"""The graphmpc Zenoh service, one module per concern.

- `service.py`: `Service`, the session and the wiring of queryables, subscribers and publishers;
- `instance.py`: one served problem (solver, lock, swap, ownership by a bridge);
- `wiring.py`: one instance's Zenoh callbacks, workers and alive token;
- `workers.py`: the bounded queues that run solves and swaps off Zenoh's callback threads;
- `limits.py`: what one request may cost; `precompile.py`: a swap's test compile in a child;
- `codec.py`: JSON payloads to pydantic messages and errors to ErrorReply.

The key space and the session configuration are part of the contract and live in
`schemas/keys.py` and `schemas/session.py`, so clients need nothing from here.
"""

from typing import Any

__all__ = ["DEFAULT_QUEUE", "Service"]


def __getattr__(name: str) -> Any:
    # Lazy: the swap's test-compile child (`python -m service.server.precompile`) imports this
    # package first, and must not pay for gtsam and zenoh before it has checked the limits.
    if name in __all__:
        from service.server import service

        return getattr(service, name)
    raise AttributeError(f"module 'service.server' has no attribute {name!r}")
