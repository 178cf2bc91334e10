# A differential-drive rover (unicycle on SE(2)) follows timed 2-D waypoints around two discs.
name: rover
description: Unicycle on SE2 tracking a waypoint square past two disc obstacles (distance CBF).
model:
  type: expression
  position: pose
  dynamics:
    pose: "[v, 0, w]"        # body twist: forward speed, no side slip, yaw rate
  integrator: rk4
state: {pose: SE2}
controls:
  v: {dim: 1, min: [-0.3], max: [1.2]}    # forward speed, m/s
  w: {dim: 1, min: [-1.5], max: [1.5]}    # yaw rate, rad/s
horizon: {steps: 20, dt: 0.1}
reference:
  type: waypoints
  points:
    - {t: 0.0, position: [0.0, 0.0]}
    - {t: 6.0, position: [4.0, 0.0]}
    - {t: 12.0, position: [4.0, 4.0]}
    - {t: 16.0, position: [1.0, 4.0]}
factors:
  - {type: dynamics}   # held exactly: every plan satisfies the model
  - {type: reference, sigma: {pose: [0.1, 0.1, 0.5]}}
  - {type: terminal, sigma: {pose: [0.05, 0.05, 0.3]}}
  - {type: control_reference, sigma: [2.0, 2.0]}
  - {type: control_rate, sigma: [0.2, 0.3]}
  - {type: control_bounds, sigma: 0.002}
  - {type: cbf, alpha: 2.0, margin: 0.15, sigma: 0.02}
obstacles:
  - {name: rock, shape: cylinder, center: [2.0, -0.35], radius: 0.3}
  - {name: bush, shape: cylinder, center: [4.3, 2.0], radius: 0.3}
initial_state:
  pose: [0.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 3}
