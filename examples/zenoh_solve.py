"""Start a service in-process and ask it for a solve over Zenoh, as any client would.

.venv/bin/python examples/zenoh_solve.py
"""

import socket
from pathlib import Path

from clients import Client
from schemas.load import load_problem
from service.server import Service

path = Path("problems/circle.yaml")
problem = load_problem(path)
with socket.socket() as s:  # a free loopback port, so this runs beside `make run`
    s.bind(("127.0.0.1", 0))
    endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"

with Service([("circle", problem, path.read_text())], listen=[endpoint]) as service:
    with Client(endpoint, timeout=10.0) as client:
        reply = client.solve("circle", problem.initial_state, t=0.0)
        print(f"{reply.instance}: {reply.status}, {reply.solve_ms:.2f} ms, u0 {reply.controls[0]}")
