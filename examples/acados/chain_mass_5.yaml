# acados' hanging chain (examples/acados_python/chain_mass), n_mass = 5: M = 3 free masses and
# the end mass; everything else as chain_mass_3.yaml (acados' weights with its cost scaling,
# |u| <= 1, the slacked wall y >= -0.05). The free masses' accelerations are one vector-row
# literal: each row is one mass's 3-vector, the literal stacks them.
name: chain_mass_5
description: acados' hanging chain, 5 masses (3 free), end-mass velocity control, wall y >= -0.05.
model:
  type: expression
  parameters: {k: 30.3030303030303, L: 0.033, g: 9.81}   # k = D/m
  dynamics:
    p: "[v, u]"
    v:
      - "-k * (1 - L / norm(p[0:3])) * p[0:3] + k * (1 - L / norm(p[3:6] - p[0:3])) * (p[3:6] - p[0:3]) - g * e3"
      - "-k * (1 - L / norm(p[3:6] - p[0:3])) * (p[3:6] - p[0:3]) + k * (1 - L / norm(p[6:9] - p[3:6])) * (p[6:9] - p[3:6]) - g * e3"
      - "-k * (1 - L / norm(p[6:9] - p[3:6])) * (p[6:9] - p[3:6]) + k * (1 - L / norm(p[9:12] - p[6:9])) * (p[9:12] - p[6:9]) - g * e3"
  integrator: rk4
state: {p: R12, v: R9}
controls:
  u: {dim: 3, min: [-1.0, -1.0, -1.0], max: [1.0, 1.0, 1.0]}   # end-mass velocity, m/s
horizon: {steps: 40, dt: 0.2, cost_scaling: dt}
reference:
  type: setpoint
  state:
    p: [0.198, 0.0, 0.0, 0.396, 0.0, 0.0, 0.594, 0.0, 0.0, 0.792, 0.0, 0.0]
    v: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
factors:
  - {type: dynamics}   # held exactly, as acados does (multiple shooting)
  # W = 2 q: q = 1 -> sigma 0.7071, the end mass q = M + 1 = 4 -> 0.3536; R = 2e-2 -> 7.071
  - type: reference
    sigma:
      p: [0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.3536, 0.3536, 0.3536]
      v: 0.7071
  - type: terminal
    sigma:
      p: [0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.7071, 0.3536, 0.3536, 0.3536]
      v: 0.7071
  - {type: control_reference, sigma: 7.071}
  - {type: control_bounds, sigma: 0.0005}
  - type: inequality
    name: wall
    expr: "[p[1], p[4], p[7], p[10]]"
    lower: -0.05
    sigma: 0.0316
    l1: 1.0
    steps: [1, 39]
initial_state:
  p: [-0.156208, 0.369769, -0.419099, -0.227197, 0.62897, -0.421101, -0.217923, 0.815707, 0.017921, -0.208, 1.0, 1.0]
  v: [-0.736068, 0.705695, 2.434603, -0.751436, 0.744404, 3.113411, -1.007128, 1.044743, 2.925975]
solver: {type: gauss_newton, mode: converge, max_iterations: 50}
