# Issue 20's boat, as a user wrote it from the README: an unmanned surface vessel on SE(2),
# body-velocity controls, a 0.3 m/s current from the west, two buoys on its line (the first
# dead ahead) and a CBF keeping 0.5 m from them. The dynamics sigma is the README rover's
# (unused now: the model is held exactly), the soft CBF's sigma 0.02. docs/tuning.md has its
# closed-loop figures before and after the model became a constraint.
name: boat
model:
  type: expression
  position: pose
  parameters: {cx: 0.3, cy: 0.0}
  dynamics:
    pose: "[u + cx * cos(pose.theta) + cy * sin(pose.theta), v - cx * sin(pose.theta) + cy * cos(pose.theta), r]"
  integrator: rk4
state: {pose: SE2}
controls:
  u: {dim: 1, min: [-0.5], max: [1.5]}
  v: {dim: 1, min: [-0.3], max: [0.3]}
  r: {dim: 1, min: [-0.8], max: [0.8]}
horizon: {steps: 20, dt: 0.1}
reference: {type: line, start: [0.0, 0.0], end: [12.0, 0.0], speed: 1.0}
factors:
  - {type: dynamics, sigma: {pose: [0.01, 0.01, 0.01]}}
  - {type: reference, sigma: {pose: [0.05, 0.05, 0.5]}}
  - {type: terminal, sigma: {pose: [0.05, 0.05, 0.3]}}
  - {type: control_reference, sigma: [2.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.3, 0.3, 0.3]}
  - {type: control_bounds, sigma: 0.002}
  - {type: cbf, alpha: 2.0, margin: 0.5, sigma: 0.02}
obstacles:
  - {name: buoy1, shape: cylinder, center: [3.0, 0.0], radius: 0.4}
  - {name: buoy2, shape: cylinder, center: [7.0, -0.05], radius: 0.4}
initial_state: {pose: [0.0, 0.0, 0.0]}
solver: {type: gauss_newton, mode: realtime, iterations: 2}
