"""Proof of infeasibility for hard instances: a Farkas (Lagrangian) certificate checked in closed form.

For row multipliers ``y >= 0`` (unit-norm rows ``G_n a <= h_n``), every ``a`` in the box has
``y^T (G_n a - h_n) >= L(y) = sum_i min(c_i lo_i, c_i hi_i) - y^T h_n`` with ``c = G_n^T y``
(each coordinate at the bound the sign of ``c_i`` picks). If some point met every row within
``tol (1 + |h_n,k|)``, then ``y^T (G_n a - h_n) <= tol sum_k y_k (1 + |h_n,k|)``; so
``L(y)`` above that bound (plus a rounding allowance) proves that no point of the box meets the
rows even within the shared row check's tolerance. Any ``y`` may be tried: a wrong one just
fails the test. The interior point's row multipliers on an infeasible instance grow along
such a direction.

An unbounded side makes ``min c_i a_i`` minus infinity unless ``c_i = 0``; there the test
asks ``|c_i| <= tol`` (``y`` scaled to sum 1) and drops the term, so the proof holds only for
points with ``|a_i| <~ 1`` on that coordinate: approximate. The library's layers always pass a box.
"""
from __future__ import annotations

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.problem import Problem, mtv

def farkas_certified(prob: Problem, y: Tensor, tol: float, rounding: float) -> Tensor:
    """Per instance [B] bool: ``y`` [B, K] (clamped at 0) proves the hard instance infeasible.

    With both bounds the proof is exact up to float64 rounding (``rounding`` times the sums'
    magnitude is allowed for); an unbounded side
    is handled approximately (module doc).
    """
    with torch.no_grad():
        y = torch.nan_to_num(y, nan=0.0, posinf=0.0).clamp(min=0)
        scale = y.sum(-1).clamp(min=1e-300)
        y = y / scale.unsqueeze(-1)  # sum(y) = 1: the allowances below are relative
        c = mtv(prob.Gn, y)
        lo, hi = prob.lo, prob.hi
        big = torch.full_like(c, torch.inf)
        lo_v = lo.detach() if lo is not None else -big
        hi_v = hi.detach() if hi is not None else big
        at = torch.where(c > 0, lo_v, hi_v)
        unbounded = ~torch.isfinite(at)
        term = torch.where(unbounded, 0.0, c * torch.where(unbounded, 0.0, at))
        ok_unbounded = torch.where(unbounded, c.abs() <= tol, True).all(-1)
        value = term.sum(-1) - (y * prob.hn).sum(-1)
        magnitude = (c.abs() * torch.where(unbounded, 0.0, at).abs()).sum(-1) + (y * prob.hn.abs()).sum(-1)
        allowance = tol * (1 + (y * prob.hn.abs()).sum(-1)) + rounding * magnitude
        return ok_unbounded & (value > allowance) & (y.sum(-1) > 0.5)
