"""The few-row stage alone (``solvers.few_rows``): whatever it marks solved is the exact projection,
duplicate rows included (the pairwise model's ordered rows come in identical pairs), and the
instances it leaves go on to the interior point."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from safe_torchrl.safety.solvers.few_rows import few_rows_stage
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem
from test_batched_solver import RHO, enumerate_reference, make_problems


def _stage(a0, G, h, low, high, soft, sync=True):
    prob = Problem.build(*(torch.tensor(x) for x in (a0, G, h, low, high)), tight_tol=1e-12)
    return few_rows_stage(prob, rho=RHO if soft else 0.0, opt=SolverOptions(), sync=sync, grad=False)


@pytest.mark.parametrize("sync", [True, False])
@pytest.mark.parametrize("soft", [False, True])
def test_what_the_stage_marks_solved_is_the_exact_projection(soft, sync):
    rng = np.random.default_rng(5)
    a0, G, h, low, high, _ = make_problems(rng, 500, 3, 4)
    p = _stage(a0, G, h, low, high, soft, sync)
    reference, infeasible = enumerate_reference(a0, G, h, low, high, soft=soft)
    ok = p.ok.numpy()
    assert ok.mean() > 0.4  # on these generic rows the rest cycle and go on to the interior point
    assert not (ok & infeasible).any()
    a = np.clip(p.a.numpy(), low, high)
    assert np.abs(a[ok] - reference[ok]).max() < 1e-8


@pytest.mark.parametrize("soft", [False, True])
def test_duplicate_rows_are_solved_in_the_stage(soft):
    """Each row twice (what ordered pair rows of the pairwise model are): the row-space system is
    singular, and the ridge with one refinement step still solves it exactly."""
    rng = np.random.default_rng(6)
    a0, G, h, low, high, _ = make_problems(rng, 800, 6, 3, degenerate=False)
    G2, h2 = np.concatenate([G, G], 1), np.concatenate([h, h], 1)
    p = _stage(a0, G2, h2, low, high, soft)
    single = _stage(a0, G, h, low, high, soft)
    both = p.ok.numpy() & single.ok.numpy()
    assert p.ok.float().mean() >= single.ok.float().mean() - 0.02
    assert np.abs(p.a.numpy()[both] - single.a.numpy()[both]).max() < 1e-9


def test_the_sync_free_solves_used_off_the_cpu_match_lapack():
    """Off the CPU the solver replaces ``cholesky_solve`` / ``inv_ex`` (which read error codes on the
    host: a sync on CUDA) by triangular solves from the Cholesky factor; same values."""
    from safe_torchrl.safety.solvers.problem import triangular_cholesky_solve

    gen = torch.Generator().manual_seed(0)
    A = torch.randn(64, 6, 6, generator=gen, dtype=torch.float64)
    M = A @ A.mT + 0.1 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(64, 6, 2, generator=gen, dtype=torch.float64)
    L = torch.linalg.cholesky(M)
    assert torch.allclose(triangular_cholesky_solve(b, L), torch.cholesky_solve(b, L), atol=1e-10)
    eye = torch.eye(6, dtype=torch.float64).expand_as(M)
    assert torch.allclose(triangular_cholesky_solve(eye, L), torch.linalg.inv(M), atol=1e-8)


@pytest.mark.parametrize("soft", [False, True])
def test_near_parallel_pairs_of_rows_converge_in_the_stage(soft, monkeypatch):
    """Rows in near-parallel pairs (as the per-pair model's (i, j) and (j, i)): holding both gives
    multipliers of opposite signs, and the stage drops the negative one instead of reclassifying
    everything, which cycles. More instances end in the stage than with the plain rule, exactly."""
    import safe_torchrl.safety.solvers.few_rows as few_rows
    from safe_torchrl.safety.solvers.active_set import classify

    rng = np.random.default_rng(7)
    a0, G, h, low, high, _ = make_problems(rng, 600, 3, 2, degenerate=False)
    G2 = G + 0.02 * rng.normal(size=G.shape) * np.linalg.norm(G, axis=-1, keepdims=True)
    h2 = h + 0.01 * rng.uniform(-1, 1, size=h.shape)
    G, h = np.concatenate([G, G2], 1), np.concatenate([h, h2], 1)
    p = _stage(a0, G, h, low, high, soft)
    reference, infeasible = enumerate_reference(a0, G, h, low, high, soft=soft)
    ok = p.ok.numpy()
    a = np.clip(p.a.numpy(), low, high)
    assert np.abs(a[ok] - reference[ok]).max() < 1e-8
    monkeypatch.setattr(few_rows, "_next", lambda prob, st, solved, rho: classify(prob, *solved, rho))
    plain = _stage(a0, G, h, low, high, soft).ok.numpy()
    assert ok[~infeasible].mean() > plain[~infeasible].mean() + 0.1  # measured: 0.81 against 0.57-0.62
