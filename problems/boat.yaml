# A small boat (3-DOF manoeuvring model on SE(2), body velocities as state) crossing a harbour
# 10 m east of the origin, between two buoys, against a known current. Its hull is pushed by the
# water: the ground velocity is the water-relative body velocity nu plus the current rotated into
# the body frame, and the damping acts on nu. It has no sway thruster: it crabs into the current.
name: boat
description: Underactuated boat on SE2 with body velocities, crossing a current past two buoys.
model:
  type: expression
  parameters:
    m: 8.0                  # kg, with added mass
    Iz: 1.2                 # kg m^2
    Xu: 4.0                 # surge damping, N/(m/s)
    Yv: 12.0                # sway damping, N/(m/s)
    Nr: 2.5                 # yaw damping, N m/(rad/s)
    current: [0.15, -0.1]   # m/s, world ENU: what the boat knows of the water
  position: pose
  dynamics:
    pose: >-
      [nu[0] + cos(pose.theta) * current[0] + sin(pose.theta) * current[1],
       nu[1] - sin(pose.theta) * current[0] + cos(pose.theta) * current[1],
       nu[2]]
    nu: "[(X + m * nu[1] * nu[2] - Xu * nu[0]) / m, (-m * nu[0] * nu[2] - Yv * nu[1]) / m, (N - Nr * nu[2]) / Iz]"
  integrator: rk4
state: {pose: SE2, nu: R3}
controls:
  X: {dim: 1, min: [-8.0], max: [16.0]}     # surge thrust, N
  N: {dim: 1, min: [-3.0], max: [3.0]}      # yaw moment, N m
horizon: {steps: 25, dt: 0.1}
reference:
  type: waypoints
  points:
    - {t: 0.0, position: [10.0, 0.0]}
    - {t: 9.0, position: [10.0, 8.0]}
    - {t: 13.0, position: [12.5, 9.5]}
factors:
  - {type: dynamics}   # held exactly: every plan satisfies the model
  - {type: reference, sigma: {pose: [0.15, 0.15, 1.0]}}
  - {type: terminal, sigma: {pose: [0.1, 0.1, 0.5]}}
  - {type: control_reference, sigma: [10.0, 3.0]}
  - {type: control_rate, sigma: [4.0, 2.0]}
  - {type: control_bounds, sigma: 0.002}
  - {type: cbf, alpha: 1.5, margin: 0.5, sigma: 0.02}
obstacles:
  - {name: red_buoy, shape: cylinder, center: [10.4, 3.0], radius: 0.3}
  - {name: green_buoy, shape: cylinder, center: [9.6, 6.0], radius: 0.3}
initial_state:
  pose: [10.0, 0.0, 1.5708]
  nu: [0.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 3}
