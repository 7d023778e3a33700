"""The exact polish: a classification of rows and coordinates, its equality QP solved exactly, the
primal-dual active-set correction, and the optimality (KKT) check that decides "solved".

A classification marks each row inactive, active (``G_k a = h_k``) or, soft only, penalized
(``eps_k > 0``: its multiplier is the cap ``rho/2``), and each coordinate free, at low or at
high. Holding it as equalities leaves an equality-constrained QP, solved by iterative
refinement of a regularized KKT system: exact also when the active rows are linearly dependent
(duplicate or parallel rows), where only the multipliers are not unique.

Multipliers here are in unit-norm row units (``lam = nu * ||G_k||``, ``nu`` those of the
caller's rows); the internal objective is ``1/2 ||a - a0||^2 (+ rho/2 sum eps)``, so they are
half those of the paper's objective (same minimizer).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import F64, Problem, mtv, mv, spd_inverse


@dataclass
class State:
    """A classification: rows active / penalized (bool [B, K]), coordinates at low / at high (bool [B, n])."""

    active: Tensor
    penalized: Tensor
    at_lo: Tensor
    at_hi: Tensor

    def pick(self, idx: Tensor) -> "State":
        return State(self.active[idx], self.penalized[idx], self.at_lo[idx], self.at_hi[idx])

    def where(self, mask: Tensor, other: "State") -> "State":
        """This classification where ``mask`` [B], ``other``'s elsewhere."""
        m = mask.unsqueeze(-1)
        return State(*(torch.where(m, x, y) for x, y in zip(self.fields(), other.fields())))

    def put(self, idx: Tensor, part: "State") -> "State":
        """This classification with the instances ``idx`` replaced by ``part``."""
        return State(*(x.index_put((idx,), y) for x, y in zip(self.fields(), part.fields())))

    def fields(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.active, self.penalized, self.at_lo, self.at_hi


def classify(prob: Problem, a: Tensor, lam: Tensor, beta: Tensor, rho: float) -> State:
    """Primal-dual active-set rule: y = multiplier + violation, in unit-norm row units.

    Rows: y <= 0 inactive, 0 < y < cap active, y >= cap penalized (soft: ``rho > 0``; cap = the
    row's rho/2). Coordinates: a + beta above high -> at high, below low -> at low; tight -> at low.
    """
    y = lam + (mv(prob.Gn, a) - prob.hn)
    if rho:
        cap = rho / 2 * prob.norms
        active, penalized = (y > 0) & (y < cap), y >= cap
    else:
        active, penalized = y > 0, torch.zeros_like(y, dtype=torch.bool)
    zc = a + beta
    at_hi = (zc > prob.hi) if prob.hi is not None else torch.zeros_like(a, dtype=torch.bool)
    at_lo = (zc < prob.lo) if prob.lo is not None else torch.zeros_like(a, dtype=torch.bool)
    at_lo = (at_lo & ~at_hi) | prob.tight
    at_hi = at_hi & ~prob.tight
    return State(active, penalized, at_lo, at_hi)


def refine(Minv: Tensor, Gs: Tensor, a0f: Tensor, rn: Tensor, nu: Tensor, steps: int, reg: float):
    """Iterative refinement of min 1/2||x - a0f||^2 s.t. Gs x = rn (rows of Gs zero where not equalities).

    Newton steps on the KKT system regularized by ``reg`` (``[I Gs^T; Gs -reg I]``, ``Minv`` the
    inverse of its Schur complement ``I + Gs^T Gs / reg``), residuals from the unregularized one:
    the fixed point is the exact solution, and a rank-deficient ``Gs`` only leaves the
    multipliers non-unique, not the solution.
    """
    # Column vectors throughout ([B, n, 1], [B, K, 1]): each step is a few batched products.
    GsT = Gs.transpose(1, 2)
    a0f, rn, nu = a0f.unsqueeze(-1), rn.unsqueeze(-1), nu.unsqueeze(-1)
    x = torch.baddbmm(a0f, GsT, nu, alpha=-1.0)
    for _ in range(steps):
        rp = torch.baddbmm(rn, Gs, x, beta=-1.0)  # Gs x - rn
        w = torch.add(nu, rp, alpha=1.0 / reg)
        ndx = torch.bmm(Minv, torch.baddbmm(x - a0f, GsT, w))  # -dx = M^-1 (rd + Gs^T rp / reg)
        nu = torch.baddbmm(w, Gs, ndx, alpha=-1.0 / reg)  # nu + (Gs dx + rp) / reg
        x = x - ndx
    return x.squeeze(-1), nu.squeeze(-1)


@dataclass
class EqualitySystem:
    """What an equality solve factored, for the backward to reuse: the equality rows ``rows``
    [B, R] (indices into K; None: all K, in order), scaled to unit free norm (``Gs`` [B, R, n],
    ``scale`` [B, R], 0 on rows that are not equalities), ``Minv`` [B, n, n], ``free`` [B, n]
    (float 0/1)."""

    rows: Tensor | None
    Gs: Tensor
    scale: Tensor
    Minv: Tensor
    free: Tensor


def equality_solve(prob: Problem, st: State, lam0: Tensor, rho: float, opt: SolverOptions, compact: bool):
    """The exact solution of the projection with the classification ``st`` held as equalities.

    Reads ``prob``'s caller tensors detached. With ``compact`` (a host read: CPU only) the
    system holds only as many rows as the most active rows of an instance, gathered first.
    Returns ``(a, nu, lam, beta, system)``: the point [B, n], the row multipliers of the
    caller's rows [B, K] (``rho/2`` on penalized rows, 0 on inactive ones) and the same in
    unit-norm row units, the signed box multipliers [B, n] (0 on free coordinates up to
    round-off), and the :class:`EqualitySystem`.
    """
    a0, G, h, lo, hi = prob.detached()
    batch, k, n = G.shape
    free = (~(st.at_lo | st.at_hi)).to(F64)
    bnd = torch.zeros_like(a0)
    if lo is not None:
        bnd = torch.where(st.at_lo, lo, bnd)
    if hi is not None:
        bnd = torch.where(st.at_hi, hi, bnd)
    pen = st.penalized.to(F64)
    a0e = torch.baddbmm(a0.unsqueeze(-2), pen.unsqueeze(-2), G, alpha=-rho / 2).squeeze(-2) if rho else a0
    active, rows = st.active, None
    if compact:
        width = max(int(active.sum(1).max()), 1)
        if width < k:
            rows = torch.argsort((~active).to(torch.int8), dim=1, stable=True)[:, :width]
            active = active.gather(1, rows)
            Ge, he, norms, lam0 = (G.gather(1, rows.unsqueeze(-1).expand(-1, -1, n)), h.gather(1, rows),
                                   prob.norms.gather(1, rows), lam0.gather(1, rows))
    if rows is None:
        Ge, he, norms = G, h, prob.norms
    Gf = Ge * free.unsqueeze(-2)
    free_norms = torch.linalg.vector_norm(Gf, dim=-1)
    active = active & (free_norms > 0)  # a row with no free coordinate left cannot be an equality
    scale = torch.where(active, free_norms, torch.inf).reciprocal()  # 0 on the other rows
    Gs = Gf * scale.unsqueeze(-1)
    rn = (he - mv(Ge, bnd)) * scale
    M = torch.bmm(Gs.transpose(1, 2), Gs) / opt.reg  # I + Gs^T Gs / reg
    M.diagonal(dim1=-2, dim2=-1).add_(1.0)
    Minv = spd_inverse(M, cholesky=n > opt.small_n)
    nun0 = torch.where(active, torch.nan_to_num(lam0) / norms * free_norms, 0.0)
    x, nun = refine(Minv, Gs, a0e * free, rn, nun0, opt.refine_steps, opt.reg)
    a = torch.addcmul(bnd, x, free)
    nu = nun * scale
    if rows is not None:
        nu = torch.zeros_like(h).scatter(1, rows, nu)
    if rho:
        nu = nu + rho / 2 * pen
    beta = a0 - a - mtv(G, nu)
    return a, nu, nu * prob.norms, beta, EqualitySystem(rows, Gs, scale, Minv, free)


def kkt_ok(prob: Problem, a: Tensor, lam: Tensor, beta: Tensor, st: State, rho: float, tol: float) -> Tensor:
    """Per instance: (a, lam, beta) satisfies the projection's KKT conditions for ``st`` to ``tol``
    (soft when ``rho > 0``). [B] bool. Relative: a row's violation in unit-norm row units to
    ``tol (1 + |h_n,k|)``, a bound's to ``tol (1 + |bound|)``, the multipliers (stationarity and
    signs) to ``tol (1 + max |a0|)``, the scale of ``a - a0`` (actions of 1e10 round at ~1e-6)."""
    viol = mv(prob.Gn, a) - prob.hn
    tol_row = tol * (1 + prob.hn.abs())
    tol_dual = tol * (1 + prob.a0.detach().abs().amax(-1, keepdim=True))
    inactive = ~st.active & ~st.penalized
    ok_rows = torch.where(inactive, viol <= tol_row, True)
    ok_rows &= torch.where(st.active, (viol.abs() <= tol_row) & (lam >= -tol_dual), True)
    if rho:
        ok_rows &= torch.where(st.active, lam <= rho / 2 * prob.norms + tol_dual, True)
        ok_rows &= torch.where(st.penalized, viol >= -tol_row, True)
    free = ~(st.at_lo | st.at_hi)
    ok_box = torch.where(free, beta.abs() <= tol_dual, True)
    if prob.lo is not None:
        lo = prob.lo.detach()
        ok_box &= torch.where(free, a >= lo - tol * (1 + lo.abs()), True)
        ok_box &= torch.where(st.at_lo & ~prob.tight, beta <= tol_dual, True)
    if prob.hi is not None:
        hi = prob.hi.detach()
        ok_box &= torch.where(free, a <= hi + tol * (1 + hi.abs()), True)
        ok_box &= torch.where(st.at_hi, beta >= -tol_dual, True)
    return ok_rows.all(-1) & ok_box.all(-1)


@dataclass
class Polished:
    """A polish's outcome per instance: the point ``a`` [B, n] (before the box clip; differentiable if the
    last solve was),
    ``lam`` [B, K] and ``beta`` [B, n] its multipliers, ``st`` the classification it solved, ``ok``
    [B] whether it passed the KKT check."""

    a: Tensor
    lam: Tensor
    beta: Tensor
    st: State
    ok: Tensor


def polish(prob: Problem, st: State, lam: Tensor, *, rho: float, rounds: int, opt: SolverOptions,
           compact: bool, last_solve=None) -> Polished:
    """From the classification ``st`` (row multipliers ``lam``), ``rounds`` active-set corrections,
    each an equality solve reclassified; then the last classification's solve, checked. The
    last solve is ``last_solve(prob, st, lam) -> (a, lam, beta)`` where given (the
    differentiable one), else :func:`equality_solve` without autograd."""
    with torch.no_grad():
        for _ in range(rounds):
            a, _, lam_new, beta, _ = equality_solve(prob, st, lam, rho, opt, compact)
            lam = lam_new * (st.active | st.penalized)
            st = classify(prob, a, lam, beta, rho)
        if last_solve is None:
            a, _, lam_new, beta, _ = equality_solve(prob, st, lam, rho, opt, compact)
    if last_solve is not None:
        a, lam_new, beta = last_solve(prob, st, lam)
    with torch.no_grad():
        ok = kkt_ok(prob, a.detach(), lam_new, beta, st, rho, opt.kkt_tol)
    return Polished(a, lam_new, beta, st, ok)


def cold_start(prob: Problem, rho: float) -> tuple[State, Tensor]:
    """The classification of the clipped action (violated rows active, clipped coordinates fixed)
    and zero row multipliers."""
    with torch.no_grad():
        a0 = prob.a0.detach()
        a = a0
        if prob.lo is not None:
            a = torch.maximum(a, prob.lo.detach())
        if prob.hi is not None:
            a = torch.minimum(a, prob.hi.detach())
        lam = torch.zeros_like(prob.hn)
        return classify(prob, a, lam, a0 - a, rho), lam

