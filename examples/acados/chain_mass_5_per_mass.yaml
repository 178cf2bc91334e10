# acados' hanging chain, 5 masses, as chain_mass_5.yaml but in its natural state layout: one
# component per mass and quantity (p1, p2, p3, pe, v1, v2, v3: seven R3 components), the layout
# the issue found `--prepare` silently skipping (gtsam's Python JacobianFactor takes at most three
# keys). Same model, weights, bounds, wall and start as chain_mass_5.yaml; the x_0 prior now
# spans seven keys and the prepared tick runs all the same (`make bench`: its feedback phase
# beside the plain tick, interleaved).
name: chain_mass_5_per_mass
description: acados' hanging chain, 5 masses (3 free), one state component per mass and quantity.
model:
  type: expression
  parameters: {k: 30.3030303030303, L: 0.033, g: 9.81}
  dynamics:
    p1: v1
    p2: v2
    p3: v3
    pe: u
    v1: "-k * (1 - L / norm(p1)) * p1 + k * (1 - L / norm(p2 - p1)) * (p2 - p1) - g * e3"
    v2: "-k * (1 - L / norm(p2 - p1)) * (p2 - p1) + k * (1 - L / norm(p3 - p2)) * (p3 - p2) - g * e3"
    v3: "-k * (1 - L / norm(p3 - p2)) * (p3 - p2) + k * (1 - L / norm(pe - p3)) * (pe - p3) - g * e3"
  integrator: rk4
state: {p1: R3, p2: R3, p3: R3, pe: R3, v1: R3, v2: R3, v3: R3}
controls:
  u: {dim: 3, min: [-1.0, -1.0, -1.0], max: [1.0, 1.0, 1.0]}
horizon: {steps: 40, dt: 0.2, cost_scaling: dt}
reference:
  type: setpoint
  state:
    p1: [0.198, 0.0, 0.0]
    p2: [0.396, 0.0, 0.0]
    p3: [0.594, 0.0, 0.0]
    pe: [0.792, 0.0, 0.0]
    v1: [0, 0, 0]
    v2: [0, 0, 0]
    v3: [0, 0, 0]
factors:
  - {type: dynamics}
  - type: reference
    sigma: {p1: 0.7071, p2: 0.7071, p3: 0.7071, pe: 0.3536, v1: 0.7071, v2: 0.7071, v3: 0.7071}
  - type: terminal
    sigma: {p1: 0.7071, p2: 0.7071, p3: 0.7071, pe: 0.3536, v1: 0.7071, v2: 0.7071, v3: 0.7071}
  - {type: control_reference, sigma: 7.071}
  - {type: control_bounds, sigma: 0.0005}
  - type: inequality
    name: wall
    expr: "[p1[1], p2[1], p3[1], pe[1]]"
    lower: -0.05
    sigma: 0.0316
    l1: 1.0
    steps: [1, 39]
initial_state:
  p1: [-0.156208, 0.369769, -0.419099]
  p2: [-0.227197, 0.62897, -0.421101]
  p3: [-0.217923, 0.815707, 0.017921]
  pe: [-0.208, 1.0, 1.0]
  v1: [-0.736068, 0.705695, 2.434603]
  v2: [-0.751436, 0.744404, 3.113411]
  v3: [-1.007128, 1.044743, 2.925975]
solver: {type: gauss_newton, mode: converge, max_iterations: 50}
