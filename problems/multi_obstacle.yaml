# Paper Fig. 8: flight through a cluttered space (spheres and cylinders) inside a geofence.
name: multi_obstacle
description: Waypoint flight through five obstacles inside a box geofence (paper Fig. 8).
model: {type: quadrotor, mass: 1.0, drag: [0.3, 0.3, 0.2], hover_thrust: 0.5}
state: {R: SO3, p: R3, v: R3}
controls:
  omega: {dim: 3, min: [-4.0, -4.0, -4.0], max: [4.0, 4.0, 4.0]}
  thrust: {dim: 1, min: [0.0], max: [25.0]}
horizon: {steps: 20, dt: 0.05}
reference:
  type: waypoints
  points:
    - {t: 0.0, position: [-4.0, -3.0, 1.0]}
    - {t: 5.0, position: [0.0, 0.0, 1.5]}
    - {t: 10.0, position: [4.0, 3.0, 1.0]}
factors:
  - {type: dynamics}   # eq. (10), held exactly: a plan the vehicle can fly
  - {type: reference, sigma: {R: 0.5, p: 0.2, v: 0.5}}
  - {type: terminal, sigma: {R: 0.3, p: 0.1, v: 0.3}}
  - {type: control_reference, sigma: [1.0, 1.0, 1.0, 2.0]}
  - {type: control_rate, sigma: [0.5, 0.5, 0.5, 1.0]}
  - {type: control_bounds, sigma: 0.01}
  - {type: vcbf, alpha: 2.0, gamma: 0.3, margin: 0.2, sigma: 0.005}
  - {type: geofence, alpha: 2.0, margin: 0.2, sigma: 0.005}
obstacles:
  - {name: s1, shape: sphere, center: [-2.0, -1.4, 1.1], radius: 0.4}
  - {name: s2, shape: sphere, center: [1.0, 0.8, 1.4], radius: 0.35}
  - {name: c1, shape: cylinder, center: [-0.8, -0.5, 0.0], radius: 0.3}
  - {name: c2, shape: cylinder, center: [2.2, 1.6, 0.0], radius: 0.3}
  - {name: s3, shape: sphere, center: [3.2, 2.6, 0.9], radius: 0.3}
geofence: {type: box, min: [-5.0, -4.0, 0.2], max: [5.0, 4.0, 3.0]}
initial_state:
  R: [1.0, 0.0, 0.0, 0.0]
  p: [-4.0, -3.0, 1.0]
  v: [0.0, 0.0, 0.0]
solver: {type: gauss_newton, mode: realtime, iterations: 1}
