"""The few-row stage: primal-dual active-set rounds on the whole batch, each one small row-space solve.

With a handful of rows (3-5 agents: K <= ``SolverOptions.few_rows``) the cost of a projection
is the number of torch ops, not their size: a 6 x 6 problem is a few thousand flops. So this
stage runs the primal-dual active-set (semismooth Newton) iteration from the clipped action's
classification on every instance at once, each round a fixed, short sequence of batched ops:

- hold the classification as equalities (rows active, coordinates at a bound; soft: rows
  penalized at their cap) and solve the equality QP in the row space: ``x = a0e - Ga^T nu`` with
  ``(Ga Ga^T) nu = Ga a0e - r``, one K x K Cholesky factor (``Ga`` the active rows on the free
  coordinates, the inactive rows' block the identity);
- reclassify from the point and its multipliers (:func:`.active_set.classify`).

A classification that a round leaves unchanged is a KKT point (its multipliers have the right
signs and its point meets the other rows and the box); the stage stops when no instance's
classification changes, or after ``SolverOptions.few_rows_rounds`` rounds, and the caller checks
the KKT conditions (:func:`.active_set.kkt_ok`) as for any polish. An instance that cycles, or
whose active rows are linearly dependent (a singular factor gives non-finite values, which fail
the check), is left for the interior point. The answer is the solve of the final classification
alone, so it does not depend on the path that found it; under autograd that solve is plain torch
ops on the caller's tensors, whose derivative is the implicit one (the KKT system is linear once
the classification is fixed).
"""
from __future__ import annotations

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.active_set import Polished, State, classify, cold_start, kkt_ok
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem, mtv, mv


def row_space_solve(a0: Tensor, G: Tensor, h: Tensor, lo: Tensor | None, hi: Tensor | None, st: State,
                    rho: float) -> tuple[Tensor, Tensor, Tensor]:
    """``(a, nu, beta)``: the projection with ``st`` held as equalities, in the caller's units: ``nu``
    [B, K] the row multipliers of ``1/2 ||a - a0||^2 (+ rho/2 sum eps)`` (``rho/2`` on penalized
    rows), ``beta`` [B, n] the signed box multipliers (0 on free coordinates).

    Differentiable in every tensor argument (``beta`` only as far as the caller needs it). A row
    held active whose free part is zero makes the factor singular: the result is then not
    finite or fails the KKT check, and the instance goes on to the interior point.
    """
    dtype = a0.dtype
    fixed = st.at_lo | st.at_hi
    free = (~fixed).to(dtype)
    active = st.active.to(dtype)
    a0e = a0 - mtv(G, st.penalized.to(dtype) * (rho / 2)) if rho else a0
    # The point with every fixed coordinate at its bound and the free ones at a0e.
    target = a0e
    if hi is not None:
        target = torch.where(st.at_hi, hi, target)
    if lo is not None:
        target = torch.where(st.at_lo, lo, target)
    # (Ga Ga^T + diag(inactive)) nu = G target - h on the active rows, 0 elsewhere; Ga = active rows, free part.
    Ga = G * free.unsqueeze(-2) * active.unsqueeze(-1)
    S = torch.baddbmm(torch.diag_embed(1.0 - active), Ga, Ga.transpose(1, 2))
    rhs = (mv(G, target) - h) * active
    nu = torch.cholesky_solve(rhs.unsqueeze(-1), torch.linalg.cholesky_ex(S)[0]).squeeze(-1)
    w = mtv(G, nu)
    a = target - free * w
    beta = a0e - a - w
    if rho:
        nu = nu + st.penalized.to(dtype) * (rho / 2)
    return a, nu, beta


def _round(prob: Problem, st: State, rho: float):
    """One equality solve of ``st`` on the detached problem: ``(a, lam, beta)`` in the units of
    :func:`.active_set.classify` (``lam`` for unit-norm rows)."""
    a, nu, beta = row_space_solve(*prob.detached(), st, rho)
    return a, nu * prob.norms, beta


def _changed(new: State, old: State) -> Tensor:
    """[B] bool: the instances whose classification differs."""
    return ((new.active ^ old.active) | (new.penalized ^ old.penalized)).any(-1) | (
        (new.at_lo ^ old.at_lo) | (new.at_hi ^ old.at_hi)).any(-1)


def few_rows_stage(prob: Problem, *, rho: float, opt: SolverOptions, sync: bool, grad: bool) -> Polished:
    """Active-set rounds from the clipped action's classification (module doc), then the final
    classification's solve (through autograd where ``grad``) and its KKT check. ``sync`` (the CPU):
    each round solves only the instances whose classification changed in the last one, and the
    rounds stop when none did; else every round solves every instance."""
    with torch.no_grad():
        st, _ = cold_start(prob, rho)
        a, lam, beta = _round(prob, st, rho)
        if sync:
            idx, part, part_st, solved = None, prob, st, (a, lam, beta)
        for _ in range(opt.few_rows_rounds):
            if not sync:
                st = classify(prob, a, lam, beta, rho)
                a, lam, beta = _round(prob, st, rho)
                continue
            new = classify(part, *solved, rho)
            moved = _changed(new, part_st).nonzero().squeeze(1)
            if moved.numel() == 0:
                break
            idx = moved if idx is None else idx[moved]
            part, part_st = prob.pick(idx), new.pick(moved)
            solved = _round(part, part_st, rho)
            st = st.put(idx, part_st)
            a, lam, beta = (x.index_put((idx,), y) for x, y in zip((a, lam, beta), solved))
        ok = kkt_ok(prob, a, lam, beta, st, rho, opt.kkt_tol)
    if grad:
        # The same solve through autograd, for the instances that passed; the others (theirs is
        # replaced later) solve a harmless stand-in, so that no singular factor reaches the backward.
        nothing = torch.zeros_like(st.active)
        none_fixed = torch.zeros_like(st.at_lo)
        held = st.where(ok, State(nothing, nothing, prob.tight, none_fixed))
        a_grad, _, _ = row_space_solve(prob.a0, prob.G, prob.h, prob.lo, prob.hi, held, rho)
        a = torch.where(ok.unsqueeze(-1), a_grad, a)
    return Polished(a, lam, beta, st, ok)
