# Figure-eight tracking (paper Fig. 10): 4 m x 2 m lemniscate in 8 s, no obstacles.
name: figure_eight
description: Figure-eight tracking, 4 m x 2 m in 8 s (paper Fig. 10 scenario).
model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-4.0, -4.0, -4.0], max: [4.0, 4.0, 4.0]}
  thrust: {dim: 1, min: [0.0], max: [25.0]}
horizon: {steps: 20, dt: 0.05}
reference: {type: figure_eight, size: [2.0, 2.0], period: 8.0, height: 1.0}
factors:
  - {type: dynamics}   # eq. (10), held exactly: a plan the vehicle can fly
  - {type: reference, sigma: {R: 0.5, p: 0.1, v: 0.5}}
  - {type: terminal, sigma: {R: 0.3, p: 0.05, v: 0.3}}
  - {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}
  - {type: control_bounds, sigma: 0.01}
initial_state:
  R: [1.0, 0.0, 0.0, 0.0]
  p: [0.0, 0.0, 1.0]
  v: [1.5708, 1.5708, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 1}
