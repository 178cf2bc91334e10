# Paper Fig. 6: a ball in elliptical motion at 2.4 m/s crosses a hover-and-line task;
# velocity-extended CBF, sweep gamma (0 is the pure distance CBF; larger gamma, larger margin).
name: moving_obstacle
description: Ball in elliptical motion at 2.4 m/s, velocity-extended CBF (paper Fig. 6).
model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-4.0, -4.0, -4.0], max: [4.0, 4.0, 4.0]}
  thrust: {dim: 1, min: [0.0], max: [25.0]}
horizon: {steps: 20, dt: 0.05}
reference: {type: line, start: [-3.0, 0.0, 1.0], end: [3.0, 0.0, 1.0], speed: 0.8}
factors:
  - {type: dynamics}   # eq. (10), held exactly: a plan the vehicle can fly
  - {type: reference, sigma: {R: 0.5, p: 0.2, v: 0.5}}
  - {type: terminal, sigma: {R: 0.3, p: 0.1, v: 0.3}}
  - {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}
  - {type: control_bounds, sigma: 0.01}
  - {type: vcbf, alpha: 2.0, gamma: 0.5, margin: 0.2, sigma: 0.005}
obstacles:
  - name: ball
    shape: sphere
    center: [0.0, 0.0, 1.0]
    radius: 0.3
    motion: {type: elliptical, semi_axes: [1.5, 1.0], speed: 2.4, phase: 1.5708}
initial_state:
  R: [1.0, 0.0, 0.0, 0.0]
  p: [-3.0, 0.0, 1.0]
  v: [0.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 1}
