# Fleet scenario (docs/fleet.md): eight quadrotors on a 3 m circle, 1 m up, each crossing to
# the opposite point through the centre at the same time, avoiding the others' published plans
# in 3-D. `graphmpc run problems/fleet/quad_*.yaml` flies them in-process (their own dynamics).
name: fleet_quad_3
description: Quadrotor 3 of eight swapping across a circle, avoiding the others' plans.
model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-3.0, -3.0, -3.0], max: [3.0, 3.0, 3.0]}   # body rates, rad/s
  thrust: {dim: 1, min: [0.0], max: [25.0]}                        # collective thrust, N
horizon: {steps: 20, dt: 0.05}
reference: {type: line, start: [-2.227, 2.015, 1.0], end: [2.015, -2.227, 1.0], speed: 0.8, yaw: -0.785398}
factors:
  - {type: dynamics}
  - {type: reference, sigma: {R: 0.5, p: 0.2, v: 0.5}}
  - {type: terminal, sigma: {R: 0.3, p: 0.1, v: 0.3}}
  - {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}
  - {type: control_bounds, sigma: 0.01, hard: true}
neighbours:
  instances: ["fleet_quad_*"]
  slots: 7
  radius: 0.2          # every quadrotor's, m: centres kept 0.2 + 0.2 + margin apart
  margin: 0.1
  alpha: 2.0
  gamma: 0.3           # the velocity-extended barrier (the velocity is a state)
  sigma: 0.02          # of each row: no effect on the plan, hard
  hard: true           # held by the augmented Lagrangian (docs/constraints.md)
  stale_after: 0.5
  speed_bound: 4.0     # m/s
  drop_after: 1.0
initial_state:
  R: [0.923879533, 0.0, 0.0, -0.382683432]
  p: [-2.227, 2.015, 1.0]
  v: [0.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 2}
