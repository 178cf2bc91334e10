"""Load a problem file, solve once, and see which factors are active.

.venv/bin/python examples/solve_once.py [problems/circle.yaml]
"""

import sys

from schemas.load import load_problem
from service.solver import Solver

problem = load_problem(sys.argv[1] if len(sys.argv) > 1 else "problems/circle.yaml")
solver = Solver(problem)  # compiles the factor graph once
solution = solver.solve(problem.initial_state, t=0.0)

print(f"{problem.name}: {solution.status} in {solution.solve_ms:.2f} ms, cost {solution.cost:.4g}")
print("first control:", solution.controls[0])
worst = sorted(solution.residuals.items(), key=lambda kv: -kv[1])[:5]
print("largest whitened residuals:", ", ".join(f"{k}={v:.3g}" for k, v in worst))
