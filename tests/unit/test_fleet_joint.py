"""bench/fleet_joint.py: the 4-rover swap as one problem file, checked as any problem is."""

from __future__ import annotations

from bench.fleet_joint import joint_yaml
from schemas.load import parse_problem


def test_the_joint_problem_is_a_valid_problem_of_every_rover_and_pair() -> None:
    p = parse_problem(joint_yaml("gtsam"), "fleet_joint")
    assert p.state == {f"pose_{n}": "SE2" for n in "abcd"}
    assert p.control_dim == 8 and p.solver.linear_solver == "gtsam"
    pairs = [f.name for f in p.factors if f.type == "barrier"]
    assert pairs == ["pair_ab", "pair_ac", "pair_ad", "pair_bc", "pair_bd", "pair_cd"]
    assert all(f.h.startswith(f"{1 / 0.7} - 1 / norm(") for f in p.factors if f.type == "barrier")
    lines = [f for f in p.factors if f.type == "expression"]
    assert len(lines) == 8 and sum(f.steps == "terminal" for f in lines) == 4
    # hard as the rovers' files declare: the pairwise barriers and the control bounds
    hard = {f.type: f.hard for f in p.factors if f.type in ("barrier", "control_bounds")}
    assert hard == {"barrier": True, "control_bounds": True}


def test_the_pairwise_barrier_jacobian_matches_central_differences() -> None:
    import numpy as np

    from bench.fleet_graph import pair_barrier

    fn = pair_barrier(0.7, 2.0, 0.02)
    xa, xb = [0.0, 0.0, 0.3], [0.5, 0.2, 2.9]  # 0.54 m apart, closing: the hinge is active
    ua, ub = [0.8, 0.4], [0.6, -0.2]
    row, jac = (np.asarray(o, float) for o in fn(xa, ua, xb, ub, [0.0] * 3, [0.0] * 3))
    assert row.item() > 0.0

    def at(z: np.ndarray) -> float:
        return float(fn(xa, ua + z[3:5], xb, ub + z[8:10], z[0:3], z[5:8])[0])

    eps, num = 1e-6, np.zeros(10)
    for i in range(10):
        e = np.zeros(10)
        e[i] = eps
        num[i] = (at(e) - at(-e)) / (2 * eps)
    np.testing.assert_allclose(jac.ravel(), num, rtol=1e-6, atol=1e-6)


def test_the_joint_graph_is_each_rovers_chain_and_pair_factors_between_them() -> None:
    from bench.fleet_graph import KEYS_APART, run

    got = run(duration=0.3, iterations=1)  # three ticks: it builds, solves and flies
    # 4 rovers x (21 stages + 19 control-rate factors) + 6 pairs x 20 steps
    assert got["pair_factors"] == 120 and got["factors"] == 4 * 40 + 120
    assert got["min_distance_m"] > 3.0 and got["contacts"] == 0  # at their corners
    assert KEYS_APART > 1000  # rover i's keys from i * KEYS_APART: no horizon reaches the next
