"""The differentiable last equality solve: an autograd.Function whose backward is the implicit derivative
of the KKT conditions with the classification held fixed (nothing is unrolled)."""
from __future__ import annotations

import torch

from safe_torchrl.safety.solvers.active_set import equality_solve, refine
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem, mtv


class ActiveSetProjection(torch.autograd.Function):
    """``(a, lam, beta)`` of :func:`~.active_set.equality_solve`, ``a`` differentiable in ``a0, G, h, lo, hi``.

    Backward: the adjoint system ``[I C^T; C 0] [w_a; w_nu] = [grad_a; 0]`` (``C`` the equality
    rows and the fixed coordinates) by the forward's factor: ``w_a`` is ``grad_a`` projected onto
    the null space of ``C``, ``w_nu`` its multipliers.
    """

    @staticmethod
    def forward(ctx, a0, G, h, lo, hi, prob: Problem, st, lam0, rho: float, opt: SolverOptions, compact: bool):
        a, nu, lam, beta, system = equality_solve(prob, st, lam0, rho, opt, compact)
        ctx.save_for_backward(a, nu, prob.G.detach())
        ctx.system, ctx.box, ctx.opt = system, (st.at_lo, st.at_hi), opt
        ctx.mark_non_differentiable(lam, beta)
        return a, lam, beta

    @staticmethod
    def backward(ctx, grad_a, _grad_lam, _grad_beta):
        a, nu, G = ctx.saved_tensors
        sys, opt = ctx.system, ctx.opt
        g = torch.nan_to_num(grad_a)
        zeros = torch.zeros_like(sys.scale)
        w_free, w_nun = refine(sys.Minv, sys.Gs, g * sys.free, zeros, zeros, opt.refine_steps, opt.reg)
        w_a = w_free * sys.free
        w_nu = w_nun * sys.scale
        if sys.rows is not None:
            w_nu = torch.zeros_like(nu).scatter(1, sys.rows, w_nu)
        grad_G = None
        if ctx.needs_input_grad[1]:  # -(nu w_a^T + w_nu a^T) per row, as one batched product
            grad_G = torch.bmm(torch.stack((nu, w_nu), -1).neg_(), torch.stack((w_a, a), 1))
        grad_lo = grad_hi = None
        if ctx.needs_input_grad[3] or ctx.needs_input_grad[4]:
            w_box = (g - mtv(G, w_nu)) * (1 - sys.free)
            at_lo, at_hi = ctx.box
            grad_lo = torch.where(at_lo, w_box, 0.0) if ctx.needs_input_grad[3] else None
            grad_hi = torch.where(at_hi, w_box, 0.0) if ctx.needs_input_grad[4] else None
        return w_a, grad_G, w_nu, grad_lo, grad_hi, None, None, None, None, None, None
