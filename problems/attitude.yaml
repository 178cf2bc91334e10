# A spacecraft's 170° pitch-over that passes through pitch 90°: an Euler-angle (ZYX) formulation
# meets gimbal lock on this path; on SO(3) it is one smooth geodesic.
name: attitude
description: Rigid-body attitude slew of 170 degrees through pitch 90 (no Euler-angle singularity).
model: {type: rigid_body_attitude, inertia: [0.05, 0.06, 0.04]}
state: {R: SO3, omega: R3}
controls:
  torque: {dim: 3, min: [-0.05, -0.05, -0.05], max: [0.05, 0.05, 0.05]}
horizon: {steps: 30, dt: 0.1}
reference:
  type: attitude
  keyframes:
    - {t: 0.0, q: [1.0, 0.0, 0.0, 0.0]}
    # 170° about the body y axis: the ZYX pitch angle passes 90° on the way
    - {t: 6.0, q: [0.0871557, 0.0, 0.9961947, 0.0]}
factors:
  - {type: dynamics}   # held exactly: every plan satisfies the model
  - {type: reference, sigma: {R: 0.2, omega: 0.5}}
  - {type: terminal, sigma: {R: 0.05, omega: 0.1}}
  - {type: control_reference, sigma: 0.05}
  - {type: control_rate, sigma: 0.02}
  - {type: control_bounds, sigma: 0.001}
initial_state:
  R: [1.0, 0.0, 0.0, 0.0]
  omega: [0.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 2}
