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


def leaning_rows(rng: np.random.Generator, batch: int):
    """give_way's problems under random exploration: 2 agents (n = 4) in the box +-cos(pi/8), the
    8 rows of the octagon inscribed in the unit disc, and 4 weak obstacle rows per agent (norm
    ~1.5e-3), each on one coordinate with a cross term a tenth of a percent of its size, through
    a point inside; actions at the box's corners half the time."""
    c = np.cos(np.pi / 8)
    low, high = np.full((batch, 4), -c), np.full((batch, 4), c)
    a0 = rng.uniform(-1, 1, size=(batch, 4))
    a0 = np.where(rng.random((batch, 4)) < 0.5, np.sign(a0), a0)
    diag = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) / np.sqrt(2)
    octagon = np.zeros((8, 4))
    octagon[:4, :2], octagon[4:, 2:] = diag, diag
    weak = np.zeros((batch, 8, 4))
    coord = rng.integers(0, 2, size=(batch, 8)) + 2 * (np.arange(8) >= 4)
    sign = rng.choice([-1.0, 1.0], size=(batch, 8))
    np.put_along_axis(weak, coord[..., None], sign[..., None], axis=2)
    own = np.zeros_like(weak)  # the cross term on the agent's other coordinate (a static row is an agent's own)
    own[:, :4, :2], own[:, 4:, 2:] = 1.0, 1.0
    weak += 1e-3 * rng.normal(size=weak.shape) * own
    weak *= 1.5e-3
    inside = rng.uniform(-0.5 * c, 0.5 * c, size=(batch, 4))  # meets every row: the problems are feasible
    h_weak = np.einsum("bkn,bn->bk", weak, inside) + 1.5e-3 * rng.uniform(0.0, 0.3, size=(batch, 8))
    G = np.concatenate([weak, np.broadcast_to(octagon, (batch, 8, 4))], 1)
    h = np.concatenate([h_weak, np.full((batch, 8), c)], 1)
    return a0, G, h, low, high


def test_rows_leaning_on_a_clipped_coordinate_end_in_the_stage(monkeypatch):
    """An active row whose free part is (nearly) nothing, because the clip put its coordinate at a
    bound, cannot be held: with many rows the stage frees that coordinate from its bound
    (``_release``). Without it most such instances cycle and go on to the interior point; with it
    they end in the stage, exactly (CLARABEL)."""
    import safe_torchrl.safety.solvers.few_rows as few_rows
    from test_batched_solver import _clarabel

    rng = np.random.default_rng(8)
    a0, G, h, low, high = leaning_rows(rng, 300)
    prob = Problem.build(*(torch.tensor(x) for x in (a0, G, h, low, high)), tight_tol=1e-12)
    stage = lambda: few_rows_stage(prob, rho=0.0, opt=SolverOptions(), sync=True, grad=False, many=True)  # noqa: E731
    p = stage()
    ok = p.ok.numpy()
    a = np.clip(p.a.numpy(), low, high)
    for i in np.flatnonzero(ok)[:60]:
        ref, infeasible = _clarabel(a0[i], G[i], h[i], low[i], high[i], soft=False)
        assert not infeasible and np.abs(a[i] - ref).max() <= 1e-6
    monkeypatch.setattr(few_rows, "_release", lambda prob, st, tol: st)
    plain = stage().ok.numpy()
    assert ok.mean() > 0.95 and ok.mean() > plain.mean() + 0.2, (ok.mean(), plain.mean())  # measured: 0.99, 0.17


def test_the_compact_solve_is_the_full_one():
    """Holding only the active rows (many rows) gives the full row-space solve's point and
    multipliers, penalized rows included, wherever the classification can be held."""
    from safe_torchrl.safety.solvers.active_set import State
    from safe_torchrl.safety.solvers.few_rows import row_space_solve

    gen = torch.Generator().manual_seed(3)
    B, K, n = 200, 16, 4
    a0, G, h = (torch.randn(B, n, generator=gen, dtype=torch.float64), torch.randn(B, K, n, generator=gen,
                dtype=torch.float64), torch.randn(B, K, generator=gen, dtype=torch.float64))
    lo, hi = -torch.ones(B, n, dtype=torch.float64), torch.ones(B, n, dtype=torch.float64)
    u = torch.rand(B, K, generator=gen)
    at = torch.rand(B, n, generator=gen)
    st = State(u < 0.15, (u > 0.15) & (u < 0.25), at < 0.2, at > 0.8)
    full = row_space_solve(a0, G, h, lo, hi, st, 10.0, 1e-10, compact=False)
    part = row_space_solve(a0, G, h, lo, hi, st, 10.0, 1e-10, compact=True)
    # Where more rows are active than coordinates free the system is singular and the point
    # depends on rounding (those classifications fail the check and go on).
    consistent = st.active.sum(1) <= (~(st.at_lo | st.at_hi)).sum(1)
    assert consistent.float().mean() > 0.5
    for x, y in zip(full, part):
        assert torch.allclose(x[consistent], y[consistent], atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("soft", [False, True])
def test_many_rows_few_violated_take_the_compact_stage_exactly(soft, monkeypatch):
    """Above ``few_rows`` rows (16 here), a batch with few rows violated at the clip gets the
    stage's rounds (row-compacted) before the interior point (``many_rows_rounds``): the answers
    are CLARABEL's, every instance solved, and most of them end in the stage."""
    import safe_torchrl.safety.solvers.cascade as cascade
    from safe_torchrl.safety.projection import project
    from test_batched_solver import _clarabel

    rng = np.random.default_rng(9)
    a0, G, h, low, high = leaning_rows(rng, 200)
    seen = []
    stage = cascade.few_rows_stage

    def counted(prob, **kwargs):
        p = stage(prob, **kwargs)
        seen.append((kwargs.get("many", False), int(p.ok.sum()), len(p.ok)))
        return p

    monkeypatch.setattr(cascade, "few_rows_stage", counted)
    out = project(*(torch.tensor(x) for x in (a0, G, h)), soft=soft, rho=RHO / 2, low=torch.tensor(low),
                  high=torch.tensor(high))
    assert (out.status == 0).all()
    many, ended, selected = seen[0]
    assert many and selected == 200 and ended > (0.3 if soft else 0.9) * selected, seen  # measured: soft 79, hard 196
    for i in range(0, 200, 5):
        ref, _ = _clarabel(a0[i], G[i], h[i], low[i], high[i], soft)
        assert np.abs(out.action[i].numpy() - ref).max() <= 1e-6
