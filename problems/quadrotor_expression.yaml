# problems/circle.yaml with its quadrotor preset written out: eq. (24) with linear body drag as an
# expression model (what `model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2]}` expands to).
# The preset's flat feed-forward (attitude tilted along a + g e3, body rates and thrust from the
# path) is preset-only: here the reference factor's attitude target is the path heading, level,
# and the control reference is hover thrust.
name: quadrotor_expression
description: circle.yaml's quadrotor (eq. 24 with drag) as an expression model.
model:
  type: expression
  parameters: {m: 1.0, g: 9.81, D: [0.3, 0.3, 0.2]}   # kg, m/s^2, N/(m/s)
  position: p
  dynamics:
    R: "omega"                                                   # body rates
    p: "v"
    v: "R @ (thrust / m * e3 - diag(D) @ R.T @ v / m) - g * e3"  # thrust along body z, drag
  integrator: eq10
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-3.0, -3.0, -3.0], max: [3.0, 3.0, 3.0]}   # body rates, rad/s
  thrust: {dim: 1, min: [0.0], max: [25.0], reference: [9.81]}     # collective thrust, N (m g)
horizon: {steps: 20, dt: 0.05}
reference: {type: circle, radius: 2.0, speed: 1.5, height: 1.0}
factors:
  - {type: dynamics}   # eq. (10), held exactly: a plan the vehicle can fly
  - {type: reference, sigma: {R: 0.5, p: 0.1, v: 0.5}}
  - {type: terminal, sigma: {R: 0.3, p: 0.05, v: 0.3}}
  - {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}
  - {type: control_bounds, sigma: 0.01}
  - {type: vcbf, alpha: 2.0, gamma: 0.3, margin: 0.2, sigma: 0.05}
obstacles:
  - {name: ball, shape: sphere, center: [0.0, 2.0, 1.0], radius: 0.3}
initial_state:
  R: [1.0, 0.0, 0.0, 0.0]
  p: [2.0, 0.0, 1.0]
  v: [0.0, 1.5, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 2}
