"""safe_torchrl.safety.project against an independent cvxpy solve (Clarabel, tight tolerances).

Every solver-generic test runs for each backend in ``SOLVERS`` (conftest).
"""
from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch

from conftest import SOLVERS
from safe_torchrl.safety import Projection, project

TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}
# Agreement asked of a backend against the reference, on solutions of size ~1. cvxpylayers
# (diffcp) solves the QP in its second-order-cone epigraph form; with large multipliers a
# feasibility residual of 1e-10 there moves the solution by up to ~2e-5 (measured), and
# tighter solver tolerances do not improve it.
ATOLS = {"cvxpylayers": 1e-4, "batched": 1e-6}


def atol_for(solver: str) -> float:
    return ATOLS.get(solver, 1e-6)


# Finite-difference step and tolerances: the step must be large against the solution error
# (cvxpylayers ~1e-5) and small against the distance to the next change of active set.
FD = {"cvxpylayers": {"step": 1e-3, "abs": 1e-2, "rel": 1e-2},
      "batched": {"step": 1e-5, "abs": 1e-4, "rel": 1e-4}}


def fd_for(solver: str) -> dict:
    return FD.get(solver, FD["batched"])

pytestmark = pytest.mark.parametrize("solver", SOLVERS)


def reference(a0, G, h, *, soft, rho=None, low=None, high=None):
    """One instance with cvxpy + Clarabel: (action, slack, multipliers of G a <= h (+ eps)) or None
    when the hard problem is infeasible."""
    a0, G, h = (np.asarray(t, dtype=np.float64) for t in (a0, G, h))
    a = cp.Variable(a0.shape[0])
    cons = []
    if soft:
        eps = cp.Variable(h.shape[0])
        cons += [G @ a <= h + eps, eps >= 0]
        objective = 0.5 * cp.sum_squares(a - a0) + rho * cp.sum(eps)  # project's rho: against 1/2 ||a - a0||^2
    else:
        cons += [G @ a <= h]
        objective = 0.5 * cp.sum_squares(a - a0)
    if low is not None:
        cons.append(a >= np.asarray(low, dtype=np.float64))
    if high is not None:
        cons.append(a <= np.asarray(high, dtype=np.float64))
    problem = cp.Problem(cp.Minimize(objective), cons)
    problem.solve(solver=cp.CLARABEL, **TIGHT)
    if problem.status in ("infeasible", "infeasible_inaccurate"):
        return None
    assert problem.status == "optimal", problem.status
    slack = eps.value if soft else np.zeros(h.shape[0])
    return a.value, slack, cons[0].dual_value


def random_problems(batch, n=6, k=6, *, feasible=True, seed=0, dtype=torch.float64):
    """Proposed actions often outside the box [-1, 1]; with ``feasible`` a point strictly
    inside the box satisfies G a <= h, so the hard problem has a solution."""
    g = torch.Generator().manual_seed(seed)
    action = 1.5 * torch.randn(batch, n, generator=g, dtype=torch.float64)
    G = torch.randn(batch, k, n, generator=g, dtype=torch.float64)
    if feasible:
        inside = 1.6 * torch.rand(batch, n, generator=g, dtype=torch.float64) - 0.8
        h = torch.einsum("bkn,bn->bk", G, inside) + 0.5 * torch.rand(batch, k, generator=g, dtype=torch.float64)
    else:
        h = torch.randn(batch, k, generator=g, dtype=torch.float64)
    return action.to(dtype), G.to(dtype), h.to(dtype)


def check_against_reference(result: Projection, action, G, h, *, soft, rho=None, low=None, high=None, atol):
    for b in range(action.shape[0]):
        lo = None if low is None else (low if low.ndim == 1 else low[b])
        hi = None if high is None else (high if high.ndim == 1 else high[b])
        ref = reference(action[b], G[b], h[b], soft=soft, rho=rho, low=lo, high=hi)
        assert ref is not None
        np.testing.assert_allclose(result.action[b].double().numpy(), ref[0], atol=atol, rtol=0)
        np.testing.assert_allclose(result.slack[b].double().numpy(), ref[1], atol=atol, rtol=0)
        assert not result.infeasible[b]


def test_hard_matches_reference(solver):
    action, G, h = random_problems(12, seed=1)
    low, high = -torch.ones(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)
    result = project(action, G, h, soft=False, low=low, high=high, solver=solver)
    assert result.action.shape == (12, 6) and result.slack.shape == (12, 6) and result.infeasible.shape == (12,)
    assert torch.all(result.slack == 0)
    check_against_reference(result, action, G, h, soft=False, low=low, high=high, atol=atol_for(solver))
    # the problems are not trivial: the projection moves every action, constraints are active
    assert (result.action - action).norm(dim=1).min() > 1e-2
    assert ((torch.einsum("bkn,bn->bk", G, result.action) - h).abs() < 1e-6).any()


def test_hard_without_box_and_with_per_instance_box(solver):
    action, G, h = random_problems(6, seed=2)
    result = project(action, G, h, soft=False, solver=solver)
    check_against_reference(result, action, G, h, soft=False, atol=atol_for(solver))
    g = torch.Generator().manual_seed(3)
    low = -1 - torch.rand(6, 6, generator=g, dtype=torch.float64)
    high = 1 + torch.rand(6, 6, generator=g, dtype=torch.float64)
    result = project(action, G, h, soft=False, low=low, high=high, solver=solver)
    check_against_reference(result, action, G, h, soft=False, low=low, high=high, atol=atol_for(solver))
    # a one-sided box
    result = project(action, G, h, soft=False, high=0.5, solver=solver)
    half = torch.full((6,), 0.5, dtype=torch.float64)
    check_against_reference(result, action, G, h, soft=False, high=half, atol=atol_for(solver))


@pytest.mark.parametrize("rho", [0.5, 10.0, 1000.0])
def test_soft_matches_reference(solver, rho):
    action, G, h = random_problems(10, feasible=False, seed=4)  # many are infeasible as hard problems
    low, high = -torch.ones(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)
    result = project(action, G, h, soft=True, rho=rho, low=low, high=high, solver=solver)
    check_against_reference(result, action, G, h, soft=True, rho=rho, low=low, high=high, atol=atol_for(solver))
    assert torch.all(result.slack >= 0)
    assert not result.infeasible.any()



@pytest.mark.parametrize("rho", [0.5, 10.0])
def test_every_backend_takes_projects_rho(solver, rho):
    """A backend's ``solve`` (solvers/__init__.py: "the contract of project") weighs the slack by
    the same rho as :func:`project`, against 1/2 ||a - action||^2 (the cvxpy reference's form)."""
    from safe_torchrl.safety.solvers import get_solver

    action, G, h = random_problems(10, feasible=False, seed=4)
    box = torch.ones(10, 6, dtype=torch.float64)
    result = get_solver(solver)(action, G, h, soft=True, rho=rho, low=-box, high=box)
    check_against_reference(result, action, G, h, soft=True, rho=rho, low=-box[0], high=box[0],
                            atol=atol_for(solver))

def test_soft_equals_hard_above_the_largest_multiplier(solver):
    action, G, h = random_problems(8, seed=5)
    low, high = -torch.ones(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)
    hard = project(action, G, h, soft=False, low=low, high=high, solver=solver)
    duals = [reference(action[b], G[b], h[b], soft=False, low=low, high=high)[2] for b in range(8)]
    lam_max = max(float(np.max(d)) for d in duals)
    assert lam_max > 0.1  # constraints are active with real multipliers
    soft = project(action, G, h, soft=True, rho=1.2 * lam_max, low=low, high=high, solver=solver)
    torch.testing.assert_close(soft.action, hard.action, atol=atol_for(solver), rtol=0)
    assert soft.slack.abs().max() < atol_for(solver)
    # below the largest multiplier, the instance holding it is no longer solved exactly
    worst = int(np.argmax([np.max(d) for d in duals]))
    under = project(action[worst:worst + 1], G[worst:worst + 1], h[worst:worst + 1], soft=True,
                    rho=0.5 * lam_max, low=low, high=high, solver=solver)
    assert (under.action[0] - hard.action[worst]).abs().max() > 1e-4
    assert under.slack.max() > 1e-4


def _infeasible_batch():
    """Instances 1 and 3 are infeasible (1: two opposite rows; 3: a row the box cannot meet)."""
    action, G, h = random_problems(5, n=4, k=4, seed=6)
    G, h = G.clone(), h.clone()
    row = torch.tensor([1.0, -2.0, 0.5, 1.0], dtype=torch.float64)
    G[1, 0], h[1, 0] = row, -1.0  # row . a <= -1
    G[1, 1], h[1, 1] = -row, -1.0  # row . a >= 1
    G[3, 0] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    h[3, 0] = -1.5  # a_0 <= -1.5, but the box says a_0 >= -1
    return action, G, h


def test_infeasible_hard_is_flagged_and_clipped(solver):
    action, G, h = _infeasible_batch()
    low, high = -torch.ones(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64)
    for b in (1, 3):
        assert reference(action[b], G[b], h[b], soft=False, low=low, high=high) is None
    result = project(action, G, h, soft=False, low=low, high=high, solver=solver)
    assert result.infeasible.tolist() == [False, True, False, True, False]
    for b in (1, 3):
        torch.testing.assert_close(result.action[b], action[b].clamp(-1, 1), rtol=0, atol=0)
    keep = [0, 2, 4]
    check_against_reference(Projection(result.action[keep], result.slack[keep], result.infeasible[keep]),
                            action[keep], G[keep], h[keep], soft=False, low=low, high=high, atol=atol_for(solver))
    # the soft problem is always feasible, and solves the same instances
    soft = project(action, G, h, soft=True, rho=50.0, low=low, high=high, solver=solver)
    assert not soft.infeasible.any()
    check_against_reference(soft, action, G, h, soft=True, rho=50.0, low=low, high=high, atol=atol_for(solver))
    assert soft.slack[1].max() > 0.1 and soft.slack[3].max() > 0.1


def test_degenerate_rows(solver):
    action, G, h = random_problems(4, seed=7)
    G, h = G.clone(), h.clone()
    G[0, 2], h[0, 2] = 0.0, 0.0  # a zero row, trivially met (0 <= 0)
    G[1, 3:], h[1, 3:] = 0.0, 1.0  # three zero rows
    G[2, 1], h[2, 1] = G[2, 0], h[2, 0]  # a duplicate row
    G[3, :] = G[3, 0]  # all rows the same row
    h[3, :] = h[3, 0]
    low, high = -torch.ones(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)
    for soft in (False, True):
        result = project(action, G, h, soft=soft, rho=1000.0, low=low, high=high, solver=solver)
        check_against_reference(result, action, G, h, soft=soft, rho=1000.0, low=low, high=high,
                                atol=atol_for(solver))
    # a zero row with h < 0 can never be met: infeasible when hard, slack = -h when soft
    G2, h2 = G.clone(), h.clone()
    h2[0, 2] = -0.25
    hard = project(action, G2, h2, soft=False, low=low, high=high, solver=solver)
    assert hard.infeasible.tolist() == [True, False, False, False]
    soft = project(action, G2, h2, soft=True, rho=1000.0, low=low, high=high, solver=solver)
    assert soft.slack[0, 2].item() == pytest.approx(0.25, abs=atol_for(solver))
    check_against_reference(soft, action, G2, h2, soft=True, rho=1000.0, low=low, high=high, atol=atol_for(solver))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_output_respects_the_box_exactly(solver, dtype):
    action, G, h = random_problems(32, seed=8, dtype=dtype)
    action = 3 * action  # far outside the box
    for soft in (False, True):
        result = project(action, G, h, soft=soft, low=-1.0, high=1.0, solver=solver)
        assert result.action.dtype == dtype and result.slack.dtype == dtype
        assert bool((result.action >= -1).all()) and bool((result.action <= 1).all())
        assert bool((result.action.abs() > 1 - 1e-4).any())  # the box is active, and still held exactly


def _directions(seed, *shapes):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*s, generator=g, dtype=torch.float64) for s in shapes]


@pytest.mark.parametrize("soft", [False, True])
def test_gradients_match_central_differences(solver, soft):
    """Directional derivatives of a scalar loss of (action, slack), w.r.t. action, G and h."""
    action, G, h = random_problems(3, n=4, k=3, seed=9, feasible=not soft)
    low, high = -torch.ones(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64)
    w_a, w_s = _directions(10, (3, 4), (3, 3))
    rho = 5.0  # soft: small enough that some slacks are nonzero

    def loss(a, g_, h_):
        out = project(a, g_, h_, soft=soft, rho=rho, low=low, high=high, solver=solver)
        return (out.action * w_a).sum() + (out.slack * w_s).sum()

    inputs = [t.clone().requires_grad_(True) for t in (action, G, h)]
    value = loss(*inputs)
    grads = torch.autograd.grad(value, inputs)
    assert all(torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 1e-3
    fd = fd_for(solver)
    step = fd["step"]
    for which, d in enumerate(_directions(11, (3, 4), (3, 3, 4), (3, 3))):
        plus = [t + step * d if i == which else t for i, t in enumerate((action, G, h))]
        minus = [t - step * d if i == which else t for i, t in enumerate((action, G, h))]
        with torch.no_grad():
            numeric = (loss(*plus) - loss(*minus)) / (2 * step)
        analytic = (grads[which] * d).sum()
        name = ("action", "G", "h")[which]
        assert analytic.item() == pytest.approx(numeric.item(), abs=fd["abs"], rel=fd["rel"]), name


def test_gradcheck_hard(solver):
    action, G, h = random_problems(2, n=3, k=2, seed=12)

    def f(a, g_, h_):
        return project(a, g_, h_, soft=False, low=-1.0, high=1.0, solver=solver).action

    inputs = tuple(t.clone().requires_grad_(True) for t in (action, G, h))
    fd = fd_for(solver)
    assert torch.autograd.gradcheck(f, inputs, eps=fd["step"], atol=2 * fd["abs"], rtol=fd["rel"])


@pytest.mark.parametrize("rho", [0.0, -1.0])
def test_bad_rho_names_the_value(solver, rho):
    action, G, h = random_problems(2)
    with pytest.raises(ValueError, match=rf"rho.*{rho}"):
        project(action, G, h, soft=True, rho=rho, solver=solver)


def test_bad_inputs_raise(solver):
    action, G, h = random_problems(2, n=6, k=4)
    with pytest.raises(ValueError, match="'qpth'"):
        project(action, G, h, soft=True, solver="qpth")
    with pytest.raises(ValueError, match=r"\(6,\)"):
        project(action[0], G, h, soft=True, solver=solver)
    with pytest.raises(ValueError, match=r"\(2, 4, 5\)"):
        project(action, G[..., :5], h, soft=True, solver=solver)
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        project(action, G, h[:, :3], soft=True, solver=solver)
    with pytest.raises(ValueError, match=r"\(5,\)"):
        project(action, G, h, soft=True, low=-torch.ones(5, dtype=torch.float64), solver=solver)
    with pytest.raises(ValueError, match=r"low=1\.0 > high=-1\.0"):
        project(action, G, h, soft=True, low=1.0, high=-1.0, solver=solver)
    high = torch.ones(6, dtype=torch.float64)
    high[4] = -1.5
    with pytest.raises(ValueError, match=r"low=-1\.0 > high=-1\.5 \(instance 0, dimension 4\)"):
        project(action, G, h, soft=True, low=-1.0, high=high, solver=solver)


def test_non_finite_instance_is_flagged_others_solved(solver):
    action, G, h = random_problems(4, seed=13)
    action, G, h = action.clone(), G.clone(), h.clone()
    action[1, 2] = float("nan")
    G[2, 0, 0] = float("inf")
    low, high = -torch.ones(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)
    for soft in (False, True):
        result = project(action, G, h, soft=soft, low=low, high=high, solver=solver)
        assert result.infeasible.tolist() == [False, True, True, False]
        assert torch.isfinite(result.action).all() and torch.isfinite(result.slack).all()
        assert bool((result.action.abs() <= 1).all())
        torch.testing.assert_close(result.action[2], action[2].clamp(-1, 1), rtol=0, atol=0)
        keep = [0, 3]
        check_against_reference(Projection(result.action[keep], result.slack[keep], result.infeasible[keep]),
                                action[keep], G[keep], h[keep], soft=soft, rho=1000.0, low=low, high=high,
                                atol=atol_for(solver))


def test_already_safe_actions_pass_through_with_the_clip_gradient(solver):
    """Instances whose clipped action satisfies every row strictly come back as that clip, with
    zero slack and the clip's derivative (1 on free coordinates, 0 on clipped ones, none for
    G and h); the others in the same batch are solved as if alone."""
    action, G, h = random_problems(6, seed=21)
    action = action.clone()
    safe = [0, 2, 5]
    h = h.clone()
    clipped = action.clamp(-1, 1)
    h[safe] = torch.einsum("bkn,bn->bk", G[safe], clipped[safe]) + 0.1  # every row strictly satisfied
    unsafe = [1, 3, 4]
    assert (torch.einsum("bkn,bn->bk", G[unsafe], clipped[unsafe]) > h[unsafe]).any(1).all()
    for soft in (False, True):
        a = action.clone().requires_grad_()
        g = G.clone().requires_grad_()
        result = project(a, g, h, soft=soft, low=-1.0, high=1.0, solver=solver)
        assert torch.equal(result.action[safe].detach(), clipped[safe])
        assert torch.equal(result.slack[safe], torch.zeros_like(result.slack[safe]))
        assert not result.infeasible[safe].any()
        (result.action[safe].sum()).backward()
        free = (action[safe].abs() < 1).double()
        assert torch.equal(a.grad[safe], free)
        assert torch.equal(g.grad, torch.zeros_like(g.grad))
        alone = project(action[unsafe], G[unsafe], h[unsafe], soft=soft, low=-1.0, high=1.0, solver=solver)
        torch.testing.assert_close(result.action[unsafe].detach(), alone.action, rtol=0, atol=1e-12)

