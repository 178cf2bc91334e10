# A car as a kinematic bicycle (pose on SE(2), steering angle as a state): it drives 12 m down a
# road, turns left at a junction and stops 12 m up the side street. The turn is tighter than the
# car can take at speed, so the steering-angle hinge (|delta| <= 0.5 rad) is active through it.
name: car
description: Kinematic bicycle (SE2 pose + steering angle) taking a left turn and stopping.
model:
  type: expression
  parameters: {L: 2.5}       # wheelbase, m
  position: pose
  dynamics:
    pose: "[v, 0, v / L * tan(delta)]"   # body twist of the rear axle
    delta: "steer_rate"
  integrator: rk4
state: {pose: SE2, delta: R1}
controls:
  v: {dim: 1, min: [-2.0], max: [5.0]}             # rear-axle speed, m/s
  steer_rate: {dim: 1, min: [-0.6], max: [0.6]}    # rad/s
horizon: {steps: 30, dt: 0.1}
reference:
  type: waypoints
  points:
    - {t: 0.0, position: [0.0, 0.0]}
    - {t: 4.0, position: [12.0, 0.0]}
    - {t: 8.0, position: [12.0, 12.0]}     # the goal
factors:
  - {type: dynamics}   # held exactly: every plan satisfies the model
  - {type: reference, sigma: {pose: [0.3, 0.3, 0.5]}}
  - {type: terminal, sigma: {pose: [0.1, 0.1, 0.2]}}
  - {type: control_reference, sigma: [3.0, 1.0]}
  - {type: control_rate, sigma: [0.5, 0.2]}
  - {type: control_bounds, sigma: 0.002}
  - {type: inequality, name: steering_limit, expr: delta, upper: 0.5, lower: -0.5, sigma: 0.001}
  - {type: expression, name: centre_wheels, residual: delta, sigma: 1.0}
initial_state:
  pose: [0.0, 0.0, 0.0]
  delta: [0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 3}
