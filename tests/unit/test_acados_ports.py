"""acados' examples as graphmpc problems, and what porting them needed: acados' cost scaling
(`horizon.cost_scaling: dt`), vector-row dynamics, lookup tables and L1 rows on soft hinges.

Closed loops run in-process through the bench's plant (bench.plant: RKMK4 of the model's own
continuous dynamics with substeps), so the solver's integrator is not its own plant.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from bench import closed_loop as cl
from schemas.load import load_problem
from schemas.problem import Problem
from service.compiler.program import Program
from service.solver import Solver

pytestmark = pytest.mark.timeout(300)

BOUND_TOL = 1e-3


def _fly(problem: Problem, ticks: int) -> cl.Run:
    return cl.run(problem, cl.graphmpc_controller(problem), "graphmpc", ticks)


# ---------------------------------------------------------------------------- cost scaling


SCALAR = """
name: scalar
model: {type: expression, dynamics: {x: "u"}, integrator: euler}
state: {x: R1}
controls: {u: {dim: 1}}
horizon: {steps: 10, dt: 0.04}
reference: {type: setpoint, state: {x: [1.0]}}
factors:
  - {type: dynamics, sigma: {x: 0.001}}
  - {type: reference, sigma: {x: 0.1}}
  - {type: control_reference, sigma: 2.0}
  - {type: inequality, name: wall, expr: x, upper: 0.5, sigma: 0.1}
initial_state: {x: [0.5]}
solver: {mode: converge, max_iterations: 50}
"""


def _scalar(**changes) -> Problem:
    data = yaml.safe_load(SCALAR)
    for path, value in changes.items():
        *head, last = path.split(".")
        at = data
        for key in head:
            at = at[int(key)] if isinstance(at, list) else at[key]
        at[last] = value
    return Problem.model_validate(data)


def _families(problem: Problem) -> dict[str, list]:
    out: dict[str, list] = {}
    for f in Program(problem).families:
        out.setdefault(f.kind, []).append(f)
    return out


def test_cost_scaling_weighs_stage_rows_by_dt_and_keeps_the_terminal_step() -> None:
    dt = 0.04
    plain = _families(_scalar())
    scaled = _families(_scalar(**{"horizon.cost_scaling": "dt"}))
    # the reference (no terminal factor: k = 1..N) splits into its stages and its last step
    (ref,) = plain["reference"]
    stages, last = scaled["reference"]
    assert (stages.steps, last.steps) == (range(1, 10), range(10, 11))
    np.testing.assert_allclose(stages.whiten, ref.whiten * math.sqrt(dt))
    np.testing.assert_array_equal(last.whiten, ref.whiten)
    # sigma_eff = sigma / sqrt(dt) on the control reference and the soft hinge's stages
    for kind in ("control_reference", "inequality"):
        np.testing.assert_allclose(
            np.diag(scaled[kind][0].whiten), np.diag(plain[kind][0].whiten) * math.sqrt(dt)
        )
    # constraints are not costs: the dynamics and x_0's prior keep their sigma
    for kind in ("dynamics", "initial"):
        np.testing.assert_array_equal(scaled[kind][0].whiten, plain[kind][0].whiten)


def test_cost_scaling_is_the_same_problem_as_sigmas_converted_by_hand() -> None:
    dt = 0.04
    by_flag = _scalar(**{"horizon.cost_scaling": "dt", "factors.2.sigma": 2.0})
    # the same costs written out: stage sigma / sqrt(dt); the reference's k = N row stays 0.1
    by_hand = _scalar(
        **{
            "factors.1.sigma": {"x": 0.1 / math.sqrt(dt)},
            "factors.2.sigma": 2.0 / math.sqrt(dt),
            "factors.3.sigma": 0.1 / math.sqrt(dt),
        }
    )
    data = by_hand.model_dump(mode="json", exclude_unset=True)
    data["factors"].append({"type": "terminal", "sigma": {"x": 0.1}})
    data["factors"][3]["steps"] = [1, 9]  # the wall's stages; its k = N row as written
    wall_n = {"type": "inequality", "name": "wall_n", "expr": "x", "upper": 0.5, "sigma": 0.1}
    data["factors"].append({**wall_n, "steps": "terminal"})
    by_hand = Problem.model_validate(data)
    a = Solver(by_flag).solve({"x": [0.2]}, 0.0)
    b = Solver(by_hand).solve({"x": [0.2]}, 0.0)
    xa = [float(np.ravel(s["x"])[0]) for s in a.states]
    xb = [float(np.ravel(s["x"])[0]) for s in b.states]
    np.testing.assert_allclose(xa, xb, atol=1e-8)
    assert max(xa) > 0.45  # and the plan went somewhere: the wall and the target both act


def test_cost_scaling_refuses_a_control_rate_it_would_not_scale() -> None:
    data = yaml.safe_load(SCALAR)
    data["horizon"]["cost_scaling"] = "dt"
    data["factors"].append({"type": "control_rate", "sigma": 1.0})
    with pytest.raises(ValidationError, match="cost_scaling: dt does not scale a control_rate"):
        Problem.model_validate(data)


# ------------------------------------------------------------------------------------- L1


def _violation(problem: Problem) -> float:
    sol = Solver(problem).solve({"x": [0.5]}, 0.0)
    return max(float(np.ravel(s["x"])[0]) for s in sol.states) - 0.5


def test_an_l1_row_holds_a_wall_an_l2_hinge_lets_go_of() -> None:
    plain = _violation(_scalar())
    weak = _violation(_scalar(**{"factors.3.l1": 1.0}))
    exact = _violation(_scalar(**{"factors.3.l1": 1000.0}))
    # the target pulls with a multiplier ~ (1 - 0.5) / 0.1^2 = 50 at the wall: an L1 weight
    # above it holds the row to about l1_width, one below it does not
    assert plain > 0.2 and weak > 0.15
    assert exact < 2e-3


def test_l1_rows_are_their_own_named_family_and_never_count_as_violations() -> None:
    fams = _families(_scalar(**{"factors.3.l1": 5.0, "factors.3.l1_width": 0.01}))
    (l1,) = fams["l1"]
    (hinge,) = fams["inequality"]
    assert not l1.hinge and l1.steps == hinge.steps
    assert [t for t, _ in l1.names] == ["wall.l1[{k}]"]
    # the row is sqrt(2 w delta (sqrt(1 + (s/delta)^2) - 1)) at violation s
    w, delta, s = 5.0, 0.01, 0.03
    x = np.array([0.5 + s])
    r = np.asarray(l1.fn(x, np.zeros(l1.params))[0] if l1.params else l1.fn(x, [])[0]).ravel()
    assert r[0] == pytest.approx(math.sqrt(2 * w * delta * (math.sqrt(1 + (s / delta) ** 2) - 1)))


@pytest.mark.parametrize("scaling", ["none", "dt"])
def test_the_nlp_baseline_slacks_an_l1_hinge_with_the_same_cost(scaling: str) -> None:
    from bench.casadi_baseline import CasadiMpc

    # an l1 weight below the target's pull: the wall gives way, by as much in both solvers
    problem = _scalar(**{"factors.3.l1": 10.0, "horizon.cost_scaling": scaling})
    ours = Solver(problem).solve({"x": [0.5]}, 0.0)
    theirs = CasadiMpc(problem).solve({"x": [0.5]}, 0.0)
    assert theirs.status == "converged"
    xa = [float(np.ravel(s["x"])[0]) for s in ours.states]
    xb = [float(np.ravel(s["x"])[0]) for s in theirs.states]
    assert max(xa) - 0.5 > 0.1  # crossed: a hard wall in the baseline would give 0
    np.testing.assert_allclose(xa, xb, atol=1e-4)


def test_l1_is_refused_on_a_hard_row() -> None:
    with pytest.raises(ValidationError, match="l1 is a soft row's penalty"):
        _scalar(**{"factors.3.l1": 1.0, "factors.3.hard": True})


# ---------------------------------------------------------------------------------- ports


def test_pendulum_on_cart_with_acados_weights_swings_up_within_bounds() -> None:
    problem = load_problem("problems/pendulum_on_cart.yaml")
    assert problem.horizon.cost_scaling == "dt"
    solver = Solver(problem)
    plant = cl.Plant(problem)
    dt, up_at, forces = problem.horizon.dt, None, []
    for i in range(40):
        sol = solver.solve(plant.state(), i * dt)
        u = np.concatenate([np.ravel(sol.controls[0][c]) for c in problem.controls])
        forces.append(float(u[0]))
        plant.step(u, dt)
        theta = math.remainder(float(plant.x["q"][1]), 2 * math.pi)
        if abs(theta) < 0.1 and up_at is None:
            up_at = (i + 1) * dt
        if up_at is not None and (i + 1) * dt > up_at + 0.5:
            assert abs(theta) < 0.1  # and it stays up
    assert up_at is not None and up_at <= 1.0
    assert max(abs(f) for f in forces) <= 80.0 + BOUND_TOL
    assert max(abs(f) for f in forces) > 60.0  # the swing-up uses the actuator


def test_chain_with_vector_row_dynamics_settles_its_end_mass() -> None:
    problem = load_problem("problems/chain_mass_3.yaml")
    assert problem.expression_model.dynamics["p"] == "[v, u]"  # rows of 3-vectors, stacked
    solver = Solver(problem)
    plant = cl.Plant(problem)
    dt, flown = problem.horizon.dt, []
    for i in range(20):
        sol = solver.solve(plant.state(), i * dt)
        u = np.ravel(sol.controls[0]["u"])
        flown.append(u)
        plant.step(u, dt)
    end = np.asarray(plant.x["p"][3:6], float)
    start = np.asarray(problem.initial_state["p"][3:6], float)
    target = np.array([0.396, 0.0, 0.0])
    assert np.linalg.norm(start - target) > 1.0
    assert np.linalg.norm(end - target) < 0.08  # 4 s: from 1.6 m away to within 8 cm
    assert np.max(np.abs(flown)) <= 1.0 + BOUND_TOL
    assert np.max(np.abs(flown)) > 0.9  # it had to push at the bound to get there


RACE = """
name: frenet_car
description: a kinematic car along a track in Frenet coordinates, its curvature from a table
model:
  type: expression
  parameters: {L: 0.5}
  dynamics:
    s: "v * cos(e[1]) / (1 - e[0] * interp(kappa, s))"
    e: >-
      [v * sin(e[1]),
       v / L * tan(delta) - interp(kappa, s) * v * cos(e[1]) / (1 - e[0] * interp(kappa, s))]
    v: "a"
  integrator: rk4
state: {s: R1, e: R2, v: R1}     # arc length, [lateral offset, heading error], speed
controls:
  a: {dim: 1, min: [-3.0], max: [3.0]}
  delta: {dim: 1, min: [-0.5], max: [0.5]}
tables:
  kappa:                          # a straight, a left arc of radius 2 m, a straight
    method: linear
    x: [0.0, 4.0, 5.0, 8.0, 9.0, 30.0]
    values: [0.0, 0.0, 0.5, 0.5, 0.0, 0.0]
horizon: {steps: 20, dt: 0.1}
reference:
  type: setpoint
  state: {e: [0.0, 0.0], v: [2.0]}
factors:
  - {type: dynamics, sigma: {s: 0.001, e: 0.001, v: 0.001}}
  - {type: reference, sigma: {e: [0.05, 0.2], v: 0.5}}
  - {type: terminal, sigma: {e: [0.05, 0.2], v: 0.5}}
  - {type: control_reference, sigma: [3.0, 1.0]}
  - {type: control_bounds, sigma: 0.001}
initial_state: {s: [0.0], e: [0.2, 0.0], v: [0.0]}
solver: {type: gauss_newton, mode: realtime, iterations: 2}
"""


def test_a_race_car_follows_a_track_whose_curvature_is_a_lookup_table() -> None:
    problem = Problem.model_validate(yaml.safe_load(RACE))
    solver = Solver(problem)
    plant = cl.Plant(problem)
    dt, log = problem.horizon.dt, []
    for i in range(55):
        sol = solver.solve(plant.state(), i * dt)
        steer = float(np.ravel(sol.controls[0]["delta"])[0])
        s = float(plant.x["s"][0]) if np.ndim(plant.x["s"]) else float(plant.x["s"])
        log.append((s, steer, float(np.ravel(plant.x["e"])[0])))
        plant.step(np.concatenate([np.ravel(sol.controls[0][c]) for c in problem.controls]), dt)
    assert log[-1][0] > 9.5  # through the arc and onto the last straight
    arc = [steer for s, steer, _ in log if 5.8 < s < 7.6]
    straight = [steer for s, steer, _ in log if 2.5 < s < 4.0]
    # in the arc the car steers as the table's curvature asks, atan(L kappa) = atan(0.25)
    assert arc and np.allclose(arc, math.atan(0.25), atol=0.03)
    assert straight and np.allclose(straight, 0.0, atol=0.03)
    assert max(abs(n) for s, _, n in log if s > 2.5) < 0.02  # on the centre line throughout


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"x": [0.0, 4.0, 4.0, 8.0, 9.0, 30.0]}, "x must be strictly increasing: x[2] <= x[1]"),
        ({"values": [0.0, 0.0, 0.5]}, "values: needs 6 numbers (one per knot in x)"),
        ({"values": [[0.0] * 6, [1.0] * 5]}, "values[1]: needs 6 numbers"),
        ({"method": "bspline", "x": [0.0, 1.0, 2.0], "values": [0.0] * 3}, "at least 4 knots"),
        ({"x": [0.0, float("nan"), 2.0, 3.0, 4.0, 5.0]}, "tables.kappa.x[1]: nan is not finite"),
        ({"method": "cubic"}, "tables.kappa.method"),
    ],
)
def test_table_data_is_validated_by_field(change: dict, message: str) -> None:
    data = yaml.safe_load(RACE)
    data["tables"]["kappa"].update(change)
    with pytest.raises(ValidationError) as e:
        Problem.model_validate(data)
    assert message in str(e.value).replace("\n", " ") or message in str(e.value)


def test_a_table_name_is_a_name_of_the_problem() -> None:
    data = yaml.safe_load(RACE)
    data["tables"]["L"] = data["tables"]["kappa"]
    with pytest.raises(ValidationError, match="tables.L: the name is already used"):
        Problem.model_validate(data)
    data = yaml.safe_load(RACE)
    data["model"]["dynamics"]["v"] = "a + interp(curv, s)"
    with pytest.raises(ValidationError, match="unknown name 'curv'"):
        Problem.model_validate(data)


def test_a_bspline_table_is_generated_into_the_native_kernel() -> None:
    import casadi as ca

    data = yaml.safe_load(RACE)
    knots = np.linspace(0.0, 12.0, 25)
    curvature = 0.1 + 0.4 * np.exp(-(((knots - 6.5) / 1.5) ** 2))  # a smooth bend
    data["tables"]["kappa"] = {
        "method": "bspline",
        "x": knots.tolist(),
        "values": curvature.tolist(),
    }
    problem = Problem.model_validate(data)
    program = Program(problem)
    ref = ca.interpolant("ref", "bspline", [knots.tolist()], curvature.tolist())
    x = {"s": np.array([6.1]), "e": np.array([0.1, 0.05]), "v": np.array([2.0])}
    xi = program.continuous(x, np.array([0.0, 0.1]), 0.0)
    kappa = float(ref(6.1))
    assert 0.4 < kappa < 0.5 and float(ref(12.0)) > 0.09
    assert float(xi["s"][0]) == pytest.approx(2.0 * math.cos(0.05) / (1 - 0.1 * kappa), rel=1e-12)
    # past the last knot the table holds its end value (CasADi's own bspline gives 0 there)
    x["s"] = np.array([20.0])
    end = float(ref(12.0))
    xi = program.continuous(x, np.array([0.0, 0.1]), 0.0)
    assert float(xi["s"][0]) == pytest.approx(2.0 * math.cos(0.05) / (1 - 0.1 * end), rel=1e-12)


def test_every_soft_hinge_kind_takes_an_l1_row() -> None:
    data = load_problem("problems/rover.yaml").model_dump(mode="json", exclude_unset=True)
    data["factors"].append({"type": "barrier", "name": "lane", "h": "2 - pose.y", "alpha": 1.0})
    data["factors"][-1]["sigma"] = 0.01
    for f in data["factors"]:
        if f["type"] in ("control_bounds", "cbf", "barrier"):
            f["l1"] = 2.0
    problem = Problem.model_validate(data)
    solver = Solver(problem)
    l1 = [f for f in solver.program.families if f.kind == "l1"]
    assert sorted(t for f in l1 for t, _ in f.names) == [
        "cbf[bush].l1[{k}]",
        "cbf[rock].l1[{k}]",
        "control_bounds.l1[{k}]",
        "lane.l1[{k}]",
    ]
    sol = solver.solve(problem.initial_state, 0.0)
    assert sol.status in ("ok", "converged", "max_iterations", "constraint_violation")
    assert "cbf[rock].l1[3]" in sol.residuals


def test_the_chain_per_mass_is_the_packed_chain_in_seven_components() -> None:
    """examples/acados/chain_mass_5_per_mass.yaml (one component per mass, the layout whose
    prepared tick gtsam's three-key limit used to skip) is chain_mass_5.yaml's model, start and
    reference: both plants fly the same controls to the same states."""
    packed = load_problem("examples/acados/chain_mass_5.yaml")
    split = load_problem("examples/acados/chain_mass_5_per_mass.yaml")
    assert len(split.state) == 7 and len(packed.state) == 2

    def stacked(x: dict) -> np.ndarray:
        comps = ("p1", "p2", "p3", "pe", "v1", "v2", "v3")
        return np.concatenate([np.ravel(x[c]) for c in comps])

    def flat(x: dict) -> np.ndarray:
        return np.concatenate([np.ravel(x["p"]), np.ravel(x["v"])])

    assert np.allclose(stacked(split.initial_state), flat(packed.initial_state))
    assert np.allclose(stacked(split.reference.state), flat(packed.reference.state))
    a, b = cl.Plant(packed), cl.Plant(split)
    rng = np.random.default_rng(5)
    for _ in range(10):
        u = rng.uniform(-1.0, 1.0, 3)
        a.step(u, packed.horizon.dt)
        b.step(u, split.horizon.dt)
    np.testing.assert_allclose(stacked(b.x), flat(a.x), rtol=1e-9, atol=1e-9)
    assert np.linalg.norm(flat(a.x) - flat(packed.initial_state)) > 0.1  # it moved
