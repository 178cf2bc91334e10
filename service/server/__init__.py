"""The graphmpc Zenoh service, one module per concern.

- `service.py`: `Service`, the session and the wiring of queryables, subscribers and publishers;
- `instance.py`: one served problem (solver, lock, swap);
- `workers.py`: the bounded queues that run solves off Zenoh's callback threads;
- `codec.py`: JSON payloads to pydantic messages and errors to ErrorReply.

The key space and the session configuration are part of the contract and live in
`schemas/keys.py` and `schemas/session.py`, so clients need nothing from here.
"""

from service.server.service import DEFAULT_QUEUE, Service

__all__ = ["DEFAULT_QUEUE", "Service"]
