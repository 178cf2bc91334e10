# acados' pendulum on a cart with acados' own weights (examples/acados_python/getting_started:
# pendulum_model.py, minimal_example_ocp.py): M = 1 kg, m = 0.1 kg, l = 0.8 m, |F| <= 80 N,
# N = 20 over Tf = 1 s; Q = 2 diag(1e3, 1e3, 1e-2, 1e-2), R = 2 diag(1e-2), W_e = Q, and acados'
# cost scaling (stage costs times dt, the terminal cost not): `horizon.cost_scaling: dt` keeps
# those weights as sigma = 1/sqrt(W) (cartpole.yaml is the same swing-up with its weights
# converted by hand). From hanging down (theta = pi) to upright (theta = 0).
name: pendulum_on_cart
description: acados' pendulum-on-cart swing-up with acados' weights and cost scaling, |F| <= 80 N.
model:
  type: expression
  parameters: {M: 1.0, m: 0.1, l: 0.8, g: 9.81}
  dynamics:
    q: "dq"                  # q = [x, theta] (theta = 0 upright), dq = [v, dtheta]
    dq: >-
      [(-m * l * sin(q[1]) * dq[1] ** 2 + m * g * cos(q[1]) * sin(q[1]) + F)
         / (M + m - m * cos(q[1]) ** 2),
       (-m * l * cos(q[1]) * sin(q[1]) * dq[1] ** 2 + F * cos(q[1]) + (M + m) * g * sin(q[1]))
         / (l * (M + m - m * cos(q[1]) ** 2))]
  integrator: rk4
state: {q: R2, dq: R2}
controls:
  F: {dim: 1, min: [-80.0], max: [80.0]}   # force on the cart, N
horizon: {steps: 20, dt: 0.05, cost_scaling: dt}
reference:
  type: setpoint
  state: {q: [0.0, 0.0], dq: [0.0, 0.0]}
factors:
  - {type: dynamics}   # held exactly, as acados does (multiple shooting)
  # W = 2e3 -> sigma 0.02236, W = 2e-2 -> 7.071 (stages: sigma_eff = sigma / sqrt(dt))
  - {type: reference, sigma: {q: [0.02236, 0.02236], dq: [7.071, 7.071]}}
  - {type: terminal, sigma: {q: [0.02236, 0.02236], dq: [7.071, 7.071]}}
  - {type: control_reference, sigma: 7.071}
  # acados' bound is hard: stiff here (sigma_eff = 0.0002 / sqrt(0.05) = 0.0009 N)
  - {type: control_bounds, sigma: 0.0002}
initial_state:
  q: [0.0, 3.14159265]
  dq: [0.0, 0.0]
solver: {type: gauss_newton, mode: converge, max_iterations: 30}
