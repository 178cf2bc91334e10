"""The real-time iteration in-process: after each reply, prepare the next tick (every iteration
but the last, at the state the plan predicts), so that the solve after the state arrives is the
short feedback phase. Prints both phases' median times and the tracking error.

    .venv/bin/python examples/realtime_iteration.py
"""

import time

import numpy as np

from schemas.load import load_problem
from service.reference import ReferenceTrajectory
from service.sim.plant import make_plant
from service.solver import Solver

problem = load_problem("problems/circle.yaml")
solver = Solver(problem)
plant = make_plant(problem)
reference = ReferenceTrajectory(problem)
dt = problem.horizon.dt
feedback_ms, prepare_ms, errors, prepared = [], [], [], 0

for tick in range(int(6.0 / dt)):
    t = tick * dt
    solution = solver.solve(plant.state(), t)  # the feedback phase when tick t was prepared
    feedback_ms.append(solution.solve_ms)
    u = solution.controls[0]
    plant.step(u["omega"], u["thrust"][0], dt)
    errors.append(np.linalg.norm(plant.p - reference.kinematics(t + dt).p))
    start = time.perf_counter()
    prepared += solver.prepare(t + dt)  # before the next state arrives
    prepare_ms.append((time.perf_counter() - start) * 1000.0)

print(f"{len(feedback_ms)} ticks, {prepared} prepared")
print(f"solve after the state (feedback) median {np.median(feedback_ms[1:]):.2f} ms")
print(f"preparation before it median {np.median(prepare_ms):.2f} ms")
print(f"tracking error median {np.median(errors):.3f} m")
