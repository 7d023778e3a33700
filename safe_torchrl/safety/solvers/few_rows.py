"""The few-row stage: primal-dual active-set rounds on the whole batch, each one small row-space solve.

With a handful of rows (3-5 agents: K <= ``SolverOptions.few_rows``) the cost of a projection
is the number of torch ops, not their size: a 6 x 6 problem is a few thousand flops. So this
stage runs the primal-dual active-set (semismooth Newton) iteration from the clipped action's
classification on every instance at once, each round a fixed, short sequence of batched ops:

- hold the classification as equalities (rows active, coordinates at a bound; soft: rows
  penalized at their cap) and solve the equality QP in the row space: ``x = a0e - Ga^T nu`` with
  ``(Ga Ga^T) nu = Ga a0e - r``, one K x K Cholesky factor (``Ga`` the active rows on the free
  coordinates, the inactive rows' block the identity);
- reclassify from the point and its multipliers (:func:`.active_set.classify`), except that where
  an active row's multiplier is negative only the most negative such row is dropped (:func:`_next`).

A classification that a round leaves unchanged is a KKT point (the rule that classifies rows
and coordinates is the KKT conditions' signs, see :func:`.active_set.classify`), so the check
is that fixed point plus the accuracy of its equalities (:func:`_accurate`). On the CPU the
rounds stop when no instance moves and, on large batches, go on with the moving instances only
(:func:`_rounds`); at most ``SolverOptions.few_rows_rounds`` rounds. An instance that cycles, or
whose classification is inconsistent (its point fails the check), is left for the interior point. The answer is the solve of the final classification
alone, so it does not depend on the path that found it; under autograd that solve is plain torch
ops on the caller's tensors, whose derivative is the implicit one (the KKT system is linear once
the classification is fixed).

With many rows (``many``, CPU only: a task's obstacle and octagon rows, a large team's pair rows)
the same rounds pay where few rows are active at once: each solve then holds only the active
rows, a row that the clip left stuck on a coordinate frees it at the start (:func:`_release`),
and the rounds give up on a batch that keeps moving (:func:`_rounds`). The cascade runs them only on structured rows
(``SolverOptions.many_rows_coupling``).
"""
from __future__ import annotations

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.active_set import Polished, State, classify, cold_start
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem, cholesky_solve, mtv, mv



def row_space_solve(a0: Tensor, G: Tensor, h: Tensor, lo: Tensor | None, hi: Tensor | None, st: State,
                    rho: float, ridge: float, compact: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """``(a, nu, beta)``: the projection with ``st`` held as equalities, in the caller's units: ``nu``
    [B, K] the row multipliers of ``1/2 ||a - a0||^2 (+ rho/2 sum eps)`` (``rho/2`` on penalized
    rows), ``beta`` [B, n] the signed box multipliers (0 on free coordinates).

    Differentiable in every tensor argument (``beta`` only as far as the caller needs it). An
    inconsistent classification (contradicting active rows, an active row whose free part is
    zero) gives a point that fails the check, and the instance goes on to the interior point.
    With ``compact`` (a host read: CPU only) the factor holds only as many rows as the most active
    rows of an instance (inactive rows have zero multipliers: dropping them changes nothing).
    """
    if compact:
        return _compact_row_space_solve(a0, G, h, lo, hi, st, rho, ridge)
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
    # An active row with no free coordinate left (S_kk = 0) cannot be held: it is dropped, as an
    # inactive row (identity block, no right-hand side).
    diag = S.diagonal(dim1=-2, dim2=-1)
    held = diag > 0
    rhs = ((mv(G, target) - h) * (active * held)).unsqueeze(-1)
    # Duplicate or parallel active rows make S singular: factor it with a ridge relative to each
    # row's own scale, then one refinement step on the unregularized system (the ridge's bias is
    # then ~ridge^2; a consistent singular system still has its exact solution G^T nu).
    ridge = torch.where(held, diag * (ridge * active), 1.0)
    L = torch.linalg.cholesky_ex(S + torch.diag_embed(ridge))[0]
    nu = cholesky_solve(rhs, L)
    S = S + torch.diag_embed((~held).to(dtype))
    nu = (nu + cholesky_solve(rhs - torch.bmm(S, nu), L)).squeeze(-1)
    w = mtv(G, nu)
    a = target - free * w
    beta = a0e - a - w
    if rho:
        nu = nu + st.penalized.to(dtype) * (rho / 2)
    return a, nu, beta


def _compact_row_space_solve(a0, G, h, lo, hi, st: State, rho: float, ridge: float):
    """:func:`row_space_solve` on the active rows gathered first, the penalized rows' constant pull
    folded into ``a0``."""
    K, n = G.shape[1:]
    width = max(int(st.active.sum(1).max()), 1)
    if width >= K:
        return row_space_solve(a0, G, h, lo, hi, st, rho, ridge)
    pull = st.penalized.to(a0.dtype) * (rho / 2)
    a0e = a0 - mtv(G, pull) if rho else a0
    rows = torch.argsort((~st.active).to(torch.int8), dim=1, stable=True)[:, :width]
    active = st.active.gather(1, rows)
    part = State(active, torch.zeros_like(active), st.at_lo, st.at_hi)
    a, nu_part, beta = row_space_solve(a0e, G.gather(1, rows.unsqueeze(-1).expand(-1, -1, n)), h.gather(1, rows),
                                       lo, hi, part, 0.0, ridge)
    nu = torch.zeros_like(h).scatter(1, rows, nu_part * active)
    return a, (nu + pull if rho else nu), beta


def _round(prob: Problem, st: State, rho: float, opt: SolverOptions, compact: bool):
    """One equality solve of ``st`` on the detached problem: ``(a, lam, beta)`` in the units of
    :func:`.active_set.classify` (``lam`` for unit-norm rows)."""
    a, nu, beta = row_space_solve(*prob.detached(), st, rho, opt.few_rows_ridge, compact)
    return a, nu * prob.norms, beta


def _changed(new: State, old: State) -> Tensor:
    """[B] bool: the instances whose classification differs."""
    return ((new.active ^ old.active) | (new.penalized ^ old.penalized)).any(-1) | (
        (new.at_lo ^ old.at_lo) | (new.at_hi ^ old.at_hi)).any(-1)


def _release(prob: Problem, st: State, tol: float) -> State:
    """``st`` with the bound of each coordinate that an almost stuck active row rests on released.

    An active row whose part on the free coordinates has norm ``<= tol`` (unit-norm rows) can be
    held only by a huge move of those coordinates, or not at all (:func:`row_space_solve` drops a
    row with no free part), so the rounds never settle: a random action in a box corner, with an
    obstacle row on one coordinate that the clip pushes out, cycles there. Freed, the coordinates
    (those the row weighs more than ``tol``) are held by the row instead of the bound. Applied to
    the clip's classification, where such rows come from (in every round it only cost ops)."""
    if tol <= 0:
        return st
    fixed = st.at_lo | st.at_hi
    free_norm = torch.linalg.vector_norm(prob.Gn * (~fixed).unsqueeze(-2), dim=-1)
    stuck = st.active & (free_norm <= tol)
    release = ((prob.Gn.abs() > tol) & stuck.unsqueeze(-1)).any(-2) & ~prob.tight
    return State(st.active, st.penalized, st.at_lo & ~release, st.at_hi & ~release)


def _next(prob: Problem, st: State, solved, rho: float) -> State:
    """The next classification: the primal-dual active-set rule (:func:`.active_set.classify`),
    except where an active row's multiplier is negative, where only the most negative such row is
    dropped. Two near-parallel rows held together (the paper's rows (i, j) and (j, i) are nearly
    the same row) get large multipliers of opposite signs and a wild point; reclassifying
    everything from that point cycles, dropping the one row does not."""
    new = classify(prob, *solved, rho)
    lam = solved[1]
    negative = torch.where(st.active, lam, 0.0)
    drop = negative.argmin(-1, keepdim=True)
    has = negative.gather(-1, drop).squeeze(-1) < 0
    one = torch.zeros_like(st.active).scatter_(-1, drop, True)
    dropped = State(st.active & ~one, st.penalized, st.at_lo, st.at_hi)
    return dropped.where(has, new)


def _rounds(prob: Problem, st: State, solved, rounds: int, rho: float, opt: SolverOptions, sync: bool,
            many: bool):
    """Up to ``rounds`` active-set rounds from ``st`` (``solved`` its solve); returns the last
    classification, its solve and whether it is a fixed point [B] (reclassifying its solve leaves it
    unchanged). With ``sync``, the rounds stop when no instance moves, and once at most half of a
    batch of more than ``opt.few_rows_narrow`` instances moves, only those go on (solved as a part).
    With ``many`` (many rows, CPU): solves hold only the active rows, and after
    ``opt.many_rows_give_up_after`` rounds with more than
    half of the instances still moving the rounds stop (generic rows cycle: those go on to the
    interior point, whose cost hardly depends on how many instances it gets)."""
    for left in range(rounds, -1, -1):
        new = _next(prob, st, solved, rho)
        moved = _changed(new, st)
        if left == 0:
            return st, solved, ~moved
        if sync:
            count = int(moved.sum())
            if count == 0 or (many and rounds - left >= opt.many_rows_give_up_after and 2 * count > len(moved)):
                return st, solved, ~moved
            if len(moved) > opt.few_rows_narrow and 2 * count <= len(moved):
                keep = moved.nonzero().squeeze(1)
                part = prob.pick(keep)
                part_st = new.pick(keep)
                part_st, part_solved, part_fixed = _rounds(part, part_st, _round(part, part_st, rho, opt, many),
                                                           left - 1, rho, opt, sync, many)
                solved = tuple(x.index_put((keep,), y) for x, y in zip(solved, part_solved))
                return st.put(keep, part_st), solved, (~moved).index_put((keep,), part_fixed)
        st = new
        solved = _round(prob, st, rho, opt, many)


def _accurate(prob: Problem, a: Tensor, st: State, tol: float) -> Tensor:
    """[B] bool: ``a`` is finite and meets its active rows as equalities to ``tol`` (unit-norm rows,
    relative to ``1 + |h_n|``). With a fixed point of the rounds this is the KKT check: the
    classification rule then already holds the signs, the other rows and the box."""
    residual = (mv(prob.Gn, a) - prob.hn).abs() <= tol * (1 + prob.hn.abs())
    return (residual | ~st.active).all(-1) & torch.isfinite(a).all(-1)


def few_rows_stage(prob: Problem, *, rho: float, opt: SolverOptions, sync: bool, grad: bool,
                   many: bool = False) -> Polished:
    """Active-set rounds from the clipped action's classification (module doc), then the final
    classification's solve (through autograd where ``grad``) and its check. ``sync`` (the CPU): the
    rounds stop once no instance moves, and narrow to the instances that still move (:func:`_rounds`);
    else every round solves every instance. ``many`` (many rows, CPU only): see :func:`_rounds`."""
    with torch.no_grad():
        st = cold_start(prob, rho)[0]
        if many:
            st = _release(prob, st, opt.stuck_row_tol)
        st, (a, lam, beta), fixed = _rounds(prob, st, _round(prob, st, rho, opt, many), opt.few_rows_rounds, rho,
                                            opt, sync, many)
        ok = fixed & _accurate(prob, a, st, opt.kkt_tol)
    if grad:
        # The same solve through autograd, for the instances that passed; the others (theirs is
        # replaced later) solve a harmless stand-in, so that no singular factor reaches the backward.
        nothing = torch.zeros_like(st.active)
        stand_in = State(nothing, nothing, prob.tight, torch.zeros_like(st.at_lo))
        a_grad, _, _ = row_space_solve(prob.a0, prob.G, prob.h, prob.lo, prob.hi, st.where(ok, stand_in), rho,
                                       opt.few_rows_ridge, many)
        a = torch.where(ok.unsqueeze(-1), a_grad, a)
    return Polished(a, lam, beta, st, ok)
