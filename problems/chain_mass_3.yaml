# acados' hanging chain (examples/acados_python/chain_mass: export_chain_mass_model, main.py,
# utils.get_chain_params), n_mass = 3: a fixed mass at the origin, M = 1 free mass and the end
# mass, whose velocity is the control, joined by springs (m = 0.033 kg, D = 1 N/m, rest length
# L = 0.033 m). acados' weights as written there: Q = 2 diag(1, .., 1, M+1 on the end mass's
# position), R = 2e-2 I, W_e = Q, with acados' cost scaling (stage costs times Ts; sigma =
# 1/sqrt(W)); |u| <= 1; the wall y >= -0.05 for every mass, slacked with L2 1e3 and L1 1 (Zl, zl).
# Reference: acados' xrest (its steady-state solve keeps its straight-line initial guess, end
# mass at x = 6 L (M+1)); start: xrest pushed 5 steps by u = [-1, 1, 1], as main.py does.
name: chain_mass_3
description: acados' hanging chain, 3 masses (1 free), end-mass velocity control, wall y >= -0.05.
model:
  type: expression
  parameters: {k: 30.3030303030303, L: 0.033, g: 9.81}   # k = D/m
  dynamics:
    p: "[v, u]"            # positions [free mass, end mass]: their velocities stacked
    v: >-
      -k * (1 - L / norm(p[0:3])) * p[0:3]
      + k * (1 - L / norm(p[3:6] - p[0:3])) * (p[3:6] - p[0:3]) - g * e3
  integrator: rk4
state: {p: R6, v: R3}
controls:
  u: {dim: 3, min: [-1.0, -1.0, -1.0], max: [1.0, 1.0, 1.0]}   # end-mass velocity, m/s
horizon: {steps: 40, dt: 0.2, cost_scaling: dt}
reference:
  type: setpoint
  state:
    p: [0.198, 0.0, 0.0, 0.396, 0.0, 0.0]
    v: [0.0, 0.0, 0.0]
factors:
  - {type: dynamics}   # held exactly, as acados does (multiple shooting)
  # W = 2 q: q = 1 -> sigma 0.7071, the end mass q = M + 1 = 2 -> 0.5; R = 2e-2 -> 7.071
  - type: reference
    sigma: {p: [0.7071, 0.7071, 0.7071, 0.5, 0.5, 0.5], v: 0.7071}
  - type: terminal
    sigma: {p: [0.7071, 0.7071, 0.7071, 0.5, 0.5, 0.5], v: 0.7071}
  - {type: control_reference, sigma: 7.071}
  # acados' bounds are hard: stiff here (sigma_eff = 0.0005 / sqrt(0.2) = 0.0011)
  - {type: control_bounds, sigma: 0.0005}
  # the slacked wall: L2 Zl = 1e3 -> sigma 0.0316, plus the L1 zl = 1 (k = 1..N-1, as lbx)
  - type: inequality
    name: wall
    expr: "[p[1], p[4]]"
    lower: -0.05
    sigma: 0.0316
    l1: 1.0
    steps: [1, 39]
initial_state:
  p: [-0.240703, 0.42244, 0.321847, -0.604, 1.0, 1.0]
  v: [-0.273608, 0.310628, -0.982154]
solver: {type: gauss_newton, mode: converge, max_iterations: 50}
