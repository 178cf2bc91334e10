# Fleet scenario (docs/fleet.md): four rovers swap opposite corners of a 6 m square through
# its centre, at the same time, each lane 0.25 m right of its diagonal. Each avoids the others
# through the plans they publish on graphmpc/@v1/<instance>/plan (`neighbours:`, hard barriers);
# `graphmpc run problems/fleet/rover_*.yaml`.
name: fleet_rover_b
description: Rover b of four swapping corners through a common centre, avoiding the others' plans.
model:
  type: expression
  position: pose
  dynamics:
    pose: "[v, 0, w]"        # body twist: forward speed, no side slip, yaw rate
  integrator: rk4
state: {pose: SE2}
controls:
  v: {dim: 1, min: [-0.3], max: [1.0]}    # forward speed, m/s
  w: {dim: 1, min: [-1.5], max: [1.5]}    # yaw rate, rad/s
horizon: {steps: 20, dt: 0.1}
reference: {type: line, start: [2.823, 3.177], end: [-3.177, -2.823], speed: 0.7}
factors:
  - {type: dynamics}
  - {type: reference, sigma: {pose: [0.1, 0.1, 0.5]}}
  - {type: terminal, sigma: {pose: [0.05, 0.05, 0.3]}}
  - {type: control_reference, sigma: [2.0, 2.0]}
  - {type: control_rate, sigma: [0.2, 0.3]}
  - {type: control_bounds, sigma: 0.002, hard: true}   # held: the plan never leans on a bent bound
neighbours:
  instances: ["fleet_rover_*"]
  slots: 3
  radius: 0.3          # every rover's, m: the barrier keeps centres 0.3 + 0.3 + margin apart
  margin: 0.1
  alpha: 2.0
  sigma: 0.02          # of each row: no effect on the plan, hard
  hard: true           # held by the augmented Lagrangian (docs/constraints.md)
  stale_after: 0.5     # s
  speed_bound: 1.5     # m/s: a plan faster than this is refused (top speed 1.0)
  drop_after: 1.0      # s without a liveliness token
# `graphmpc run ... --mavlink` flies it through the MAVSDK bridge on the ground simulator
px4: {setpoint: velocity_body, velocity: "[v, 0, 0]", yaw_rate: w}
initial_state:
  pose: [2.823, 3.177, -2.356194]
# up to 50 more iterations while a hard row is violated (default 20: at the meeting, 1-14
# ticks a run ended `constraint_violation`, some plans leaning on v <= 1 beyond speed_bound)
solver: {type: gauss_newton, mode: realtime, iterations: 3, constraint_iterations: 50}
