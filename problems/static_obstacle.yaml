# Paper Fig. 5: a straight line blocked by a static vertical cylinder; distance CBF.
# Sweep alpha (e.g. 0.3 and 1.2): smaller alpha keeps a larger distance from the cylinder.
name: static_obstacle
description: Straight line through a static cylinder, distance-based CBF (paper Fig. 5).
model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-3.0, -3.0, -3.0], max: [3.0, 3.0, 3.0]}
  thrust: {dim: 1, min: [0.0], max: [25.0]}
horizon: {steps: 20, dt: 0.05}
reference: {type: line, start: [-4.0, 0.0, 1.0], end: [4.0, 0.0, 1.0], speed: 1.0}
factors:
  - {type: dynamics}   # eq. (10), held exactly: a plan the vehicle can fly
  - {type: reference, sigma: {R: 0.5, p: 0.2, v: 0.5}}
  - {type: terminal, sigma: {R: 0.3, p: 0.1, v: 0.3}}
  - {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}
  - {type: control_bounds, sigma: 0.01}
  - {type: cbf, alpha: 1.2, margin: 0.2, sigma: 0.005}
obstacles:
  # slightly off the line so the avoidance side is decided, as in the paper's figure
  - {name: pillar, shape: cylinder, center: [0.0, 0.05, 0.0], radius: 0.5}
initial_state:
  R: [1.0, 0.0, 0.0, 0.0]
  p: [-4.0, 0.0, 1.0]
  v: [1.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 1}
