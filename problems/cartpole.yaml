# acados' pendulum on a cart (examples/acados_python/pendulum_on_cart, export_pendulum_ode_model):
# cart M = 1 kg, pole m = 0.1 kg of length l = 0.8 m, force |F| <= 80 N, N = 20 over 1 s. It
# swings the pole up from hanging down (theta = pi) to upright (theta = 0) and holds it there.
name: cartpole
description: acados' pendulum-on-cart swing-up (theta = pi -> 0), |F| <= 80 N, 20 steps over 1 s.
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
horizon: {steps: 20, dt: 0.05}
reference:
  type: setpoint
  state: {q: [0.0, 0.0], dq: [0.0, 0.0]}
factors:
  - {type: dynamics}   # held exactly: every plan satisfies the model
  # acados' weights Q = diag(1e3, 1e3, 1e-2, 1e-2), R = 1e-2 as sigmas (1/sqrt(w))
  - {type: reference, sigma: {q: [0.0316, 0.0316], dq: [10.0, 10.0]}}
  - {type: terminal, sigma: {q: [0.0316, 0.0316], dq: [10.0, 10.0]}}
  - {type: control_reference, sigma: 10.0}
  - {type: control_bounds, sigma: 0.001}
initial_state:
  q: [0.0, 3.14159265]
  dq: [0.0, 0.0]
solver: {type: gauss_newton, mode: converge, max_iterations: 30}
