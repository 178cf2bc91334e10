# Hold a point 1.5 m up from a start 0.5 m off to the side: the simplest closed loop.
name: hover
description: Hover at (0, 0, 1.5) from a displaced start.
model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-3.0, -3.0, -3.0], max: [3.0, 3.0, 3.0]}
  thrust: {dim: 1, min: [0.0], max: [25.0]}
horizon: {steps: 20, dt: 0.05}
reference: {type: hover, position: [0.0, 0.0, 1.5]}
factors:
  - {type: dynamics}   # eq. (10), held exactly: a plan the vehicle can fly
  - {type: reference, sigma: {R: 0.5, p: 0.1, v: 0.5}}
  - {type: terminal, sigma: {R: 0.3, p: 0.05, v: 0.3}}
  - {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}
  - {type: control_bounds, sigma: 0.01}
initial_state:
  R: [1.0, 0.0, 0.0, 0.0]
  p: [0.5, -0.5, 1.0]
  v: [0.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 1}
