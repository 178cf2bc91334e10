"""The acados mapping (bench/acados_ocp.py) expresses graphmpc's problem: its symbols only, no
acados import, no code generation (tests/system/test_acados_baseline.py runs the solver)."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from bench.acados_ocp import INF, AcadosProblem
from schemas.load import load_problem
from service.wire import parse_state

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = sorted((ROOT / "problems").glob("*.yaml"))


def _numeric(spec: AcadosProblem, expr: ca.SX) -> ca.Function:
    return ca.Function("f", [spec.x, spec.u, spec.p], [expr])


def _stage_parameters(spec: AcadosProblem, xbar: np.ndarray, xnext: np.ndarray) -> np.ndarray:
    p = np.zeros(spec.layout.size)
    sl = spec.layout.slices
    p[sl["xbar"]], p[sl["xnext"]] = xbar, xnext
    for _fam, j in spec.gates:
        p[j] = 1.0
    return p


@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: p.stem)
def test_every_shipped_problem_maps_and_its_dynamics_vanish_on_the_model_step(path: Path) -> None:
    """δ_{k+1} = X̄_{k+1} ⊟ step(X̄_k ⊞ δ_k, u_k): zero at δ = 0 when X̄_{k+1} is the model's own
    step from X̄_k, and the model's tangent (not 0) when X̄_{k+1} = X̄_k."""
    problem = load_problem(path)
    spec = AcadosProblem(problem)
    x0 = parse_state(problem, problem.initial_state)
    xbar = np.concatenate([spec.manifolds[c].to_data(x0[c]) for c in spec.components])
    u = np.full(spec.m, 0.3)
    nxt = np.asarray(spec.step(xbar, u, 0.0)).ravel()
    f = _numeric(spec, spec.dynamics)
    zero = np.zeros(spec.nx)
    moved = np.asarray(f(zero, u, _stage_parameters(spec, xbar, nxt))).ravel()
    assert np.allclose(moved[: spec.ndelta], 0.0, atol=1e-9)
    held = np.asarray(f(zero, u, _stage_parameters(spec, xbar, xbar))).ravel()
    assert np.linalg.norm(held[: spec.ndelta]) > 1e-6
    if spec.rate is not None:  # u_{k-1} carried as state
        assert np.allclose(moved[spec.ndelta :], u)


def test_circle_rows_weights_and_bounds() -> None:
    """circle.yaml: the vCBF as one soft row (slack weight 1/σ²), the control bounds as boxes,
    the least squares whitened by the factors' sigmas."""
    problem = load_problem(ROOT / "problems" / "circle.yaml")
    spec = AcadosProblem(problem)
    assert spec.nx == 9 + 4  # δ of R, p, v; u_{k-1} for the control rate
    assert len(spec.stage.h) == 1 and spec.stage.lower == [-INF] and spec.stage.upper == [0.0]
    vcbf = next(f for f in problem.factors if f.type == "vcbf")
    assert spec.stage.soft == [(0, pytest.approx(1.0 / vcbf.sigma**2))]
    assert spec.stage.barrier == [(0, 0)]  # row 0, the vCBF's first step k = 0
    idx, lo, hi = spec.control_bounds()
    mins = np.concatenate([c.min for c in problem.controls.values()])
    maxs = np.concatenate([c.max for c in problem.controls.values()])
    assert idx.tolist() == list(range(spec.m))
    assert np.allclose(lo, mins) and np.allclose(hi, maxs)
    # at δ = 0 with the target at X̄ and u = u_ref = u_{k-1}, every least-squares row is zero;
    # a velocity error of 0.5 (σ_v = 0.5) gives rows of norm 1
    x0 = parse_state(problem, problem.initial_state)
    xbar = np.concatenate([spec.manifolds[c].to_data(x0[c]) for c in spec.components])
    p = _stage_parameters(spec, xbar, xbar)
    sl = spec.layout.slices
    for c in spec.targeted:
        p[sl[("target", c)]] = xbar[spec.data_slices[c]]
    u = np.array([0.1, -0.2, 0.3, 0.5])
    p[sl["uref"]], p[sl["rate_on"]] = u, 1.0
    x = np.concatenate([np.zeros(spec.ndelta), u])
    y = _numeric(spec, spec.y)
    assert np.allclose(np.asarray(y(x, u, p)).ravel(), 0.0, atol=1e-12)
    dv = np.zeros(spec.ndelta)
    dv[6] = 0.5  # δ of v (R, p, v in state order)
    assert np.linalg.norm(np.asarray(y(np.concatenate([dv, u]), u, p))) == pytest.approx(1.0)


def test_a_missing_wheel_is_named_with_its_fix(tmp_path: Path, monkeypatch) -> None:
    from bench import acados_env

    monkeypatch.setenv("GRAPHMPC_ACADOS_DIR", str(tmp_path))
    why = acados_env.missing()
    assert why is not None and "make acados" in why and str(tmp_path) in why
    assert acados_env.WHEEL in why
