"""Mehrotra predictor-corrector interior point on the normalized problem, batched and resumable.

It only has to get close enough for the active-set polish (:mod:`.active_set`) to read off
the right classification; the polish makes the answer exact and the optimality check decides.
"""
from __future__ import annotations

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.certificate import farkas_certified
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem, cholesky_solve, mtv, mv, spd_inverse


class _SPD:
    """A batch of SPD matrices [B, n, n], factored once, solved many times (no error raised; no sync).

    With ``inverse`` it keeps an explicit inverse (one batched LAPACK call, then each solve is one
    batched matrix-vector product: faster for small n, less accurate when ill-conditioned), else a
    Cholesky factor.
    """

    def __init__(self, M: Tensor, inverse: bool):
        self.inverse = inverse
        self.F = spd_inverse(M, cholesky=False) if inverse else torch.linalg.cholesky_ex(M)[0]

    def solve(self, b: Tensor) -> Tensor:
        """Solve M x = b for b [B, n]."""
        if self.inverse:
            return (self.F @ b.unsqueeze(-1)).squeeze(-1)
        return cholesky_solve(b.unsqueeze(-1), self.F).squeeze(-1)


class InteriorPoint:
    """Primal-dual interior point, all constraints stacked: ``C x + s = d``, ``s >= 0``, duals ``z >= 0``.

    Blocks: ``Gn a - eps + s = hn`` (``eps`` only when soft), ``-eps + s = 0`` (soft),
    ``-a + s = -lo``, ``a + s = hi`` (where the bound exists), tight coordinates substituted.
    Every block but the first starts primal feasible, and a Newton step keeps a linear residual
    at ``(1 - alpha)`` times itself, so only the first block's residual is carried. The soft
    ``eps`` and the box are eliminated from each Newton system in closed form (diagonal blocks),
    so one n x n SPD matrix is factored per iteration whatever K is. Primal and dual step lengths
    are separate (stops Mehrotra's cycling on near-parallel rows).

    ``run(iters)`` continues, ``keep(idx)`` narrows the state to some instances,
    ``point()`` reads the current iterate in the original coordinates. Hard only: on an
    infeasible instance the row multipliers grow along a Farkas direction until the iteration
    breaks down: a Cholesky factor fails, and the instance stops with its multipliers intact (an
    explicit inverse would return garbage instead, so hard problems never use one).
    ``certify()`` tries them as a certificate (:mod:`.certificate`); ``certified`` [B] latches
    the proof and stops the instance.
    """

    def __init__(self, prob: Problem, *, soft: bool, rho: float, options: SolverOptions,
                 dtype: torch.dtype = torch.float64):
        self.opt, self.soft, self.prob = options, soft, prob
        a0, lo, hi, tight = prob.a0.detach(), prob.lo, prob.hi, prob.tight
        self.a0 = torch.where(tight, torch.zeros_like(a0), a0).to(dtype)
        self.lo = torch.where(tight, -torch.ones_like(a0), lo.detach()).to(dtype) if lo is not None else None
        self.hi = torch.where(tight, torch.ones_like(a0), hi.detach()).to(dtype) if hi is not None else None
        self.G, self.h = prob.Gn.to(dtype), prob.hn.to(dtype)
        self.half_rho = (rho * prob.norms / 2).to(dtype)  # the penalty of a row scaled by 1/norm scales by norm
        B, K, n = self.G.shape
        self.o2 = K
        self.o3 = K + (K if soft else 0)
        self.o4 = self.o3 + (n if lo is not None else 0)
        self.m = self.o4 + (n if hi is not None else 0)
        self._start()

    def _start(self):
        a0, G, h, lo, hi = self.a0, self.G, self.h, self.lo, self.hi
        o2, o3, o4, m = self.o2, self.o3, self.o4, self.m
        s0_min, inset = self.opt.ipm_s0_min, self.opt.ipm_start_inset
        if lo is not None and hi is not None:
            a = lo + (hi - lo) * ((a0 - lo) / (hi - lo)).clamp(inset, 1 - inset)
        elif lo is not None:
            a = torch.maximum(a0, lo + inset)
        elif hi is not None:
            a = torch.minimum(a0, hi - inset)
        else:
            a = a0.clone()
        sz = torch.ones(a0.shape[0], 2 * m, dtype=a0.dtype, device=a0.device)  # [s | z]
        s, z = sz[:, :m], sz[:, m:]
        rp = torch.zeros(a0.shape[0], m, dtype=a0.dtype, device=a0.device)
        if self.soft:
            # Primal-feasible start on the rows: eps at the violation's positive part plus
            # ipm_soft_eps0, each row slack at eps - violation, both multipliers of a row at a
            # quarter of its cap (z_r + z_e = rho/2: the eps stationarity holds). A start with a
            # row residual lets Mehrotra's second-order term blow up on badly infeasible problems.
            viol = mv(G, a) - h
            eps = viol.clamp(min=0) + self.opt.ipm_soft_eps0
            z[:, :o2] = self.half_rho / 2
            z[:, o2:o3] = self.half_rho / 2
            s[:, o2:o3] = eps
            s[:, :o2] = eps - viol
        else:
            # Each row slack starts at its gap where that is >= s0_min (no residual there), else
            # at s0_min with the difference carried as the primal residual.
            gap = h - mv(G, a)
            s[:, :o2] = gap.clamp(min=s0_min)
            rp[:, :o2] = s[:, :o2] - gap
        if lo is not None:
            s[:, o3:o4] = self.opt.ipm_soft_box_s0 if self.soft else (a - lo).clamp(min=s0_min)
            rp[:, o3:o4] = s[:, o3:o4] - (a - lo)
        if hi is not None:
            s[:, o4:m] = self.opt.ipm_soft_box_s0 if self.soft else (hi - a).clamp(min=s0_min)
            rp[:, o4:m] = s[:, o4:m] - (hi - a)
        self.a, self.sz, self.rp = a, sz, rp
        self.certified = torch.zeros(a0.shape[0], dtype=torch.bool, device=a0.device)

    def keep(self, idx: Tensor) -> None:
        """Narrow every per-instance tensor to the instances ``idx``."""
        for name in ("a0", "lo", "hi", "G", "h", "half_rho", "a", "sz", "rp", "certified"):
            x = getattr(self, name)
            setattr(self, name, x[idx] if x is not None else None)
        self.prob = self.prob.pick(idx)

    def point(self, tight: Tensor, fixed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(a, lam, beta)``: the iterate with tight coordinates at their value, the row multipliers
        (unit-norm rows) and the signed box multipliers (high side positive)."""
        z = self.sz[:, self.m:]
        beta = torch.zeros_like(self.a)
        if self.lo is not None:
            beta = beta - z[:, self.o3:self.o4]
        if self.hi is not None:
            beta = beta + z[:, self.o4:self.m]
        f64 = fixed.dtype
        return torch.where(tight, fixed, self.a.to(f64)), z[:, :self.o2].to(f64), beta.to(f64)

    def run(self, iters: int, inverse: bool = False) -> None:
        """``iters`` more iterations; ``inverse``: solve by explicit inverses (early iterations of soft
        problems only)."""
        a0, G, lo, hi = self.a0, self.G, self.lo, self.hi
        o2, o3, o4, m, soft, half_rho = self.o2, self.o3, self.o4, self.m, self.soft, self.half_rho
        has_lo, has_hi = lo is not None, hi is not None
        B = a0.shape[0]
        a, sz, rp = self.a, self.sz, self.rp
        s, z = sz[:, :m], sz[:, m:]
        GT = G.transpose(1, 2)
        # G x as a row vector times G^T laid out [B, n, K]: half the time of the column product
        # (float32, K = 90); the copy is made once per run. Buffers reused by every iteration.
        GTc = GT.contiguous()
        WG, u = torch.empty_like(G), torch.empty_like(rp)
        dsz, dsz2 = torch.empty_like(sz), torch.empty_like(sz)
        for _ in range(iters):
            W = z / s
            mu = (s * z).mean(-1, keepdim=True)
            w1 = W[:, :o2]
            if soft:
                w2 = W[:, o2:o3]
                inv12 = (w1 + w2).reciprocal_()
                f = w1 * inv12
                weff = w2 * f
            else:
                weff = w1
            M = torch.bmm(GT, torch.mul(weff.unsqueeze(-1), G, out=WG))  # G^T W G, plus the box's diagonal below
            diag = M.diagonal(dim1=-2, dim2=-1)
            diag += 1.0
            if has_lo:
                diag += W[:, o3:o4]
            if has_hi:
                diag += W[:, o4:m]
            fac = _SPD(M, inverse)
            d = a0 - a
            Wrp = W * rp

            def newton(y, out):
                """The step for the complementarity target making ``z + q = y`` (``q`` the dz before
                the C dx term), written to ``out`` ([ds | dz]); returns da."""
                yr = y[:, :o2]
                if soft:
                    rhs_e = yr + y[:, o2:o3] - half_rho
                    yr = torch.addcmul(yr, f, rhs_e, value=-1.0)
                rhs = torch.baddbmm(d.unsqueeze(-2), yr.unsqueeze(-2), G, alpha=-1.0).squeeze(-2)  # d - G^T yr
                if has_lo:
                    rhs += y[:, o3:o4]
                if has_hi:
                    rhs -= y[:, o4:m]
                da = fac.solve(rhs)
                Gda = torch.bmm(da.unsqueeze(-2), GTc).squeeze(-2)
                # u = -C [da; de]; ds = u - rp, dz = y - z - W u.
                if soft:
                    de = torch.mul(torch.addcmul(rhs_e, w1, Gda), inv12, out=u[:, o2:o3])
                    torch.sub(de, Gda, out=u[:, :o2])
                else:
                    torch.neg(Gda, out=u[:, :o2])
                if has_lo:
                    u[:, o3:o4] = da
                if has_hi:
                    torch.neg(da, out=u[:, o4:m])
                torch.sub(u, rp, out=out[:, :m])
                torch.sub(y, z, out=out[:, m:]).addcmul_(W, u, value=-1.0)
                return da

            def max_step(dsz):
                """Largest primal and dual steps in (0, 1] keeping s, z >= 0: [B, 2, 1]."""
                worst = (dsz / sz).view(B, 2, m).amin(-1, keepdim=True)
                return worst.clamp_(max=-1.0).reciprocal_().neg_()

            newton(Wrp, dsz)
            alpha = max_step(dsz)
            v = torch.addcmul(sz.view(B, 2, m), alpha, dsz.view(B, 2, m))
            mu_aff = (v[:, 0] * v[:, 1]).mean(-1, keepdim=True)
            sigma = (mu_aff / mu).clamp_(0, 1).pow_(3)
            y = torch.addcmul(sigma * mu, dsz[:, :m], dsz[:, m:], value=-1.0).div_(s).add_(Wrp)
            da = newton(y, dsz2)
            alpha = self.opt.ipm_step_to_boundary * max_step(dsz2)
            # Converged, broken or certified instances stop moving: no NaN can arise from a vanishing slack.
            moving = (mu > self.opt.ipm_mu_min) & ~self.certified.unsqueeze(-1)
            alpha = torch.where(moving.unsqueeze(-1) & torch.isfinite(alpha), alpha, torch.zeros_like(alpha))
            sz.view(B, 2, m).addcmul_(alpha, dsz2.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0).view(B, 2, m))
            alpha_p = alpha[:, 0]
            a = torch.addcmul(a, alpha_p, da.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0))
            rp = rp * (1 - alpha_p)
        self.a, self.rp = a, rp

    def certify(self) -> Tensor:
        """Latch the instances whose current row multipliers prove them infeasible; returns ``certified``."""
        y = self.sz[:, self.m:self.m + self.o2].to(self.prob.Gn.dtype)
        self.certified |= farkas_certified(self.prob, y, self.opt.certificate_tol, self.opt.certificate_rounding)
        return self.certified
