"""project()'s input checks (finite parameters, dtypes, default backend) and the answer check
every backend applies, on problems the solvers were not designed for."""
from __future__ import annotations

import inspect
import re

import pytest
import torch

from conftest import SOLVERS
from safe_torchrl.safety import project
from safe_torchrl.safety.projection import rows_satisfied


@pytest.mark.parametrize("kwargs, needle", [
    ({"rho": float("inf")}, "rho=inf"),
    ({"low": float("nan")}, "`low` has a non-finite value"),
    ({"high": [1.0, float("inf"), 1.0, 1.0]}, "`high` has a non-finite value"),
])
@pytest.mark.parametrize("solver", SOLVERS)
def test_non_finite_parameters_are_refused(kwargs, needle, solver):
    a0, G, h = torch.zeros(2, 4), torch.randn(2, 3, 4), torch.ones(2, 3)
    with pytest.raises(ValueError, match=re.escape(needle)):
        project(a0, G, h, soft=True, solver=solver, **{"low": -1.0, "high": 1.0, **kwargs})


@pytest.mark.parametrize("solver", SOLVERS)
def test_mixed_dtypes_are_promoted_and_integers_refused(solver):
    a0, G, h = torch.zeros(2, 4), torch.randn(2, 3, 4, dtype=torch.float64), torch.ones(2, 3)
    out = project(a0, G, h, soft=False, low=-1.0, high=1.0, solver=solver)
    assert out.action.dtype == torch.float64 and out.slack.dtype == torch.float64
    with pytest.raises(TypeError, match="`action` has dtype torch.int64"):
        project(torch.zeros(2, 4, dtype=torch.long), G, h, soft=False)


def test_default_solver_is_batched():
    assert inspect.signature(project).parameters["solver"].default == "batched"


def _extreme_problems(row_scaling: bool):
    """Feasible (a = 0 meets every row) problems with actions of 1e6-1e10, rows optionally
    scaled by 1e-30 .. 1e30: far from what a collector produces."""
    g = torch.Generator().manual_seed(0)
    batch, n, k = 12, 4, 3
    a0 = torch.randn(batch, n, generator=g, dtype=torch.float64) * torch.logspace(6, 10, batch,
                                                                                  dtype=torch.float64)[:, None]
    G = torch.randn(batch, k, n, generator=g, dtype=torch.float64)
    h = torch.rand(batch, k, generator=g, dtype=torch.float64) * 0.1
    if row_scaling:
        scale = torch.logspace(-30, 30, batch, dtype=torch.float64)[:, None]
        G, h = G * scale[..., None], h * scale
    return a0, G, h


def _reference(a0, G, h, soft: bool, rho: float):
    """cvxpy + Clarabel at 1e-12 on the same problem, rows divided by their norms (the same
    feasible set; the soft penalty reweighted to match) and the objective by max|a0|."""
    import cvxpy as cp
    import numpy as np

    out = []
    for b in range(a0.shape[0]):
        norms = np.linalg.norm(G[b].numpy(), axis=1)
        Gb, hb, ab = G[b].numpy() / norms[:, None], h[b].numpy() / norms, a0[b].numpy()
        s = max(1.0, np.abs(ab).max())
        a = cp.Variable(ab.shape[0])
        objective = cp.sum_squares(a) / s - 2 * (ab / s) @ a
        constraints = [a >= -1, a <= 1]
        if soft:
            eps = cp.Variable(hb.shape[0])
            objective += (rho * norms / s) @ eps
            constraints += [Gb @ a <= hb + eps, eps >= 0]
        else:
            constraints += [Gb @ a <= hb]
        cp.Problem(cp.Minimize(objective), constraints).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                                              tol_gap_rel=1e-12, tol_feas=1e-12)
        out.append(a.value)
    return torch.tensor(np.stack(out))


@pytest.mark.parametrize("soft, row_scaling", [(False, False), (False, True), (True, False)])
@pytest.mark.parametrize("solver", SOLVERS)
def test_solves_huge_actions_and_badly_scaled_rows(soft, row_scaling, solver):
    a0, G, h = _extreme_problems(row_scaling)
    out = project(a0, G, h, soft=soft, rho=500.0, low=-1.0, high=1.0, solver=solver)  # 1000 in the reference's form
    assert not out.infeasible.any()  # every instance is feasible
    assert rows_satisfied(G, h, out.action, out.slack if soft else None).all()
    torch.testing.assert_close(out.action, _reference(a0, G, h, soft, 1000.0), atol=1e-6, rtol=0)


@pytest.mark.parametrize("solver", SOLVERS)
def test_never_passes_off_a_violating_soft_answer(solver):
    """Soft, rows scaled 1e+-30: per-row penalties from 1e-27 to 1e33, beyond any reference.
    Whatever comes back unflagged meets its rows with its slack, inside the box."""
    a0, G, h = _extreme_problems(row_scaling=True)
    out = project(a0, G, h, soft=True, rho=500.0, low=-1.0, high=1.0, solver=solver)  # 1000 in the reference's form
    solved = ~out.infeasible
    assert rows_satisfied(G[solved], h[solved], out.action[solved], out.slack[solved]).all()
    assert torch.isfinite(out.action).all() and out.action.abs().max() <= 1.0 and (out.slack >= 0).all()


def test_rows_satisfied_is_scale_invariant_and_flags_non_finite():
    G = torch.tensor([[[1.0, 0.0]], [[1e-30, 0.0]], [[1e30, 0.0]], [[1.0, 0.0]]], dtype=torch.float64)
    h = torch.tensor([[0.5], [0.5e-30], [0.5e30], [0.5]], dtype=torch.float64)
    a = torch.tensor([[0.6, 0.0], [0.6, 0.0], [0.6, 0.0], [float("nan"), 0.0]], dtype=torch.float64)
    assert rows_satisfied(G, h, a).tolist() == [False, False, False, False]  # 0.1 over, whatever the scale
    on_the_rows = torch.tensor([[0.5 + 1e-9, 0.0]] * 4, dtype=torch.float64)  # within the tolerance
    assert rows_satisfied(G, h, on_the_rows).tolist() == [True, True, True, True]
