"""The projection problem in the solver's working form: float64, rows of unit norm, tight coordinates fixed.

Every stage reads this one object: the interior point iterates on the normalized rows, the
classification, optimality check and infeasibility certificate are stated in their units
(scale-invariant), and the exact equality solve uses the caller's rows (so that its autograd
node sees them).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

F64 = torch.float64


def mv(G: Tensor, v: Tensor) -> Tensor:
    """Batched ``G @ v``: [B, K, n], [B, n] -> [B, K]."""
    return torch.bmm(G, v.unsqueeze(-1)).squeeze(-1)


def mtv(G: Tensor, v: Tensor) -> Tensor:
    """Batched ``G^T @ v``: [B, K, n], [B, K] -> [B, n]."""
    return torch.bmm(v.unsqueeze(-2), G).squeeze(-2)


def cholesky_solve(b: Tensor, L: Tensor) -> Tensor:
    """``M^-1 b`` for ``b`` [B, n, k] from the Cholesky factor ``L`` of ``M``. On the CPU, LAPACK's
    solve; elsewhere two triangular solves: ``torch.cholesky_solve`` checks LAPACK's error codes
    on the host (``_linalg_check_errors``), a host-device sync on CUDA, and these do not."""
    if L.device.type == "cpu":
        return torch.cholesky_solve(b, L)
    return triangular_cholesky_solve(b, L)


def triangular_cholesky_solve(b: Tensor, L: Tensor) -> Tensor:
    """``M^-1 b`` from ``L`` by two triangular solves (what :func:`cholesky_solve` does off the CPU)."""
    return torch.linalg.solve_triangular(L.mT, torch.linalg.solve_triangular(L, b, upper=False), upper=True)


def spd_inverse(M: Tensor, cholesky: bool) -> Tensor:
    """The inverse of the SPD matrices ``M`` [B, n, n] (never raises). On the CPU by LAPACK (``cholesky``:
    from a Cholesky factor, else ``inv_ex``); elsewhere from the Cholesky factor by triangular
    solves, which do not read error codes on the host (``inv_ex`` and ``cholesky_inverse`` do: a
    sync on CUDA)."""
    if M.device.type == "cpu":
        return torch.cholesky_inverse(torch.linalg.cholesky_ex(M)[0]) if cholesky else torch.linalg.inv_ex(M)[0]
    L = torch.linalg.cholesky_ex(M)[0]
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device).expand_as(M)
    return triangular_cholesky_solve(eye, L)


@dataclass
class Problem:
    """One batch of projections. ``a0, G, h, lo, hi``: the caller's, in float64 (may require grad;
    ``lo``/``hi`` None where unbounded). The rest is detached: ``tight`` [B, n] coordinates with
    ``hi - lo <= tight_tol`` (fixed at ``lo``); ``fixed`` [B, n] their values (0 elsewhere);
    ``norms`` [B, K] the row norms over the other coordinates (1 for a zero row);
    ``Gn = G_w / norms`` and ``hn = (h - G fixed) / norms`` the normalized rows, ``G_w`` being
    ``G`` with the tight columns zeroed."""

    a0: Tensor
    G: Tensor
    h: Tensor
    lo: Tensor | None
    hi: Tensor | None
    tight: Tensor
    fixed: Tensor
    norms: Tensor
    Gn: Tensor
    hn: Tensor

    @classmethod
    def build(cls, a0, G, h, lo, hi, tight_tol: float) -> "Problem":
        a0, G, h = a0.to(F64), G.to(F64), h.to(F64)
        lo = lo.to(F64) if lo is not None else None
        hi = hi.to(F64) if hi is not None else None
        with torch.no_grad():
            if lo is not None and hi is not None:
                tight = (hi - lo) <= tight_tol
                fixed = torch.where(tight, lo, torch.zeros_like(lo)).detach()
            else:
                tight = torch.zeros_like(a0, dtype=torch.bool)
                fixed = torch.zeros_like(a0).detach()
            Gd = G.detach()
            # On the CPU, reading whether any coordinate is tight is free and usually spares the masking.
            masked = a0.device.type != "cpu" or bool(tight.any())
            Gw = Gd * (~tight).to(F64).unsqueeze(-2) if masked else Gd
            norms = torch.linalg.vector_norm(Gw, dim=-1)
            norms = torch.where(norms > 0, norms, 1.0)
            Gn = Gw / norms.unsqueeze(-1)
            hn = ((h.detach() - mv(Gd, fixed)) if masked else h.detach()) / norms
        return cls(a0, G, h, lo, hi, tight, fixed, norms, Gn, hn)

    def pick(self, idx: Tensor) -> "Problem":
        """The instances ``idx`` (rows of every per-instance tensor)."""
        return Problem(*(None if (x := getattr(self, f.name)) is None else x[idx] for f in fields(self)))

    def detached(self) -> tuple:
        """``(a0, G, h, lo, hi)`` detached."""
        return tuple(None if x is None else x.detach() for x in (self.a0, self.G, self.h, self.lo, self.hi))
