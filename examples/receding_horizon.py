"""Close the loop in-process: the solver flies the simulated quadrotor around the circle and
past the ball, printing tracking error and clearance once a second.

    .venv/bin/python examples/receding_horizon.py
"""

import numpy as np

from schemas.load import load_problem
from service.obstacles import obstacle_truth
from service.reference import ReferenceTrajectory
from service.sim.plant import make_plant
from service.solver import Solver

problem = load_problem("problems/circle.yaml")
solver = Solver(problem)
plant = make_plant(problem)  # RK4 of eq. (24) with drag, starting at initial_state
reference = ReferenceTrajectory(problem)
ball = problem.obstacles[0]
dt = problem.horizon.dt

for tick in range(int(8.0 / dt)):
    t = tick * dt
    solution = solver.solve(plant.state(), t)
    u = solution.controls[0]
    plant.step(u["omega"], u["thrust"][0], dt)
    if tick % int(1.0 / dt) == 0:
        error = np.linalg.norm(plant.p - reference.kinematics(t + dt).p)
        clearance = np.linalg.norm(plant.p - obstacle_truth(ball, t + dt)[0]) - ball.radius
        print(f"t {t:4.1f} s  error {error:.3f} m  clearance {clearance:.3f} m  {solution.status}")
