# The default demo: a circle of radius 2 m at 1.5 m/s, 1 m up, with one ball sitting on the path.
name: circle
description: Circle r=2 m at 1.5 m/s with one sphere on the path (velocity-extended CBF).
model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-3.0, -3.0, -3.0], max: [3.0, 3.0, 3.0]}   # body rates, rad/s
  thrust: {dim: 1, min: [0.0], max: [25.0]}                        # collective thrust, N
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
