"""Batched projection backend in pure torch: interior point, exact active-set polish, implicit backward.

The projection (see :mod:`safe_torchrl.safety.projection`) is a tiny strictly convex QP
per instance, solved for the whole batch at once in float64, with no per-instance
Python loop. Three parts:

1. **Interior point.** A Mehrotra predictor-corrector primal-dual method
   (:class:`_InteriorPoint`) on a normalized copy of the problem (unit-norm rows,
   coordinates with a tight box ``low == high`` eliminated). The soft problem's slack
   variables are eliminated from each Newton system in closed form, so every
   iteration factors one n x n matrix per instance (n = action size), whatever K is.
   Primal and dual step lengths are separate (the dual residual is recomputed each
   iteration, the primal one carried), which stops Mehrotra's cycling on near-parallel rows.
2. **Exact polish.** Each constraint row is classified as inactive, active
   (``G_i a = h_i``) or, for soft, penalized (``eps_i > 0``: multiplier ``rho/2``);
   each coordinate as free or fixed at a bound. The equality-constrained QP of that
   classification is solved exactly by iterative refinement of a regularized KKT
   system (exact also when the active rows are linearly dependent: duplicate or
   parallel rows), and the classification is corrected by primal-dual active-set
   rounds. The last solve is the returned one.
3. **Implicit backward.** The last solve is a :class:`torch.autograd.Function` whose
   backward differentiates the KKT conditions of that equality QP (the implicit
   function theorem with the active set held fixed), reusing the forward's factor:
   gradients for ``action``, ``G``, ``h``, ``low`` and ``high``. Nothing is unrolled.

Where the classifications come from depends on the device:

- **CPU: a cascade.** Reading a flag on the host costs nothing there, so each stage
  keeps only the instances whose polished result fails the KKT check (``KKT_TOL``) for
  the next: first the clipped action's classification (most of a collector's instances
  end here), then the interior point, which stops at ``CHECKPOINTS_*`` to polish and
  goes on with the unfinished only. The last checkpoint's results are final.
- **Other devices (CUDA):** selecting instances would be a host-device sync, so the
  interior point runs its full fixed count (``IPM_ITERS``, ``IPM_ITERS_SOFT``) for every
  instance, then ``PDAS_ROUNDS`` rounds; nothing in the forward syncs.

A hard instance is flagged infeasible exactly when the polished point, clipped to
the box, still fails the row check every backend shares
(:func:`~safe_torchrl.safety.projection.rows_satisfied`: each row divided by its norm
may be violated by ``FEASIBILITY_TOL * (1 + |h_k| / ||G_k||)``); since a clipped point can
do no better than the smallest achievable violation, a problem infeasible by more
than that tolerance is always flagged. Flagged instances return their action clipped
to the box.

Objective convention: internally the objective is ``1/2 ||a - action||^2`` (plus
``rho/2 * sum(eps)`` when soft), so multipliers are half the ones of the paper's
objective; the minimizer is the same.
"""
from __future__ import annotations

import torch
from torch import Tensor

from safe_torchrl.safety.projection import Projection, clip_to_box, rows_satisfied

IPM_ITERS = 12  # hard problems (converge in ~8 from the gap-clamped start; margin for degenerate ones)
IPM_ITERS_SOFT = 24  # soft problems: degenerate ones (near-parallel rows, caps 1e1..1e5) need ~20-22
PDAS_ROUNDS = 3
CASCADE_DEVICES = ("cpu",)  # where unfinished instances are selected (a host-device sync elsewhere)
COLD_PDAS_ROUNDS = 1  # CPU first stage, from the clipped action: ~2/3 of the benchmark's 3-agent instances pass
RETRY_PDAS_ROUNDS = 1  # then (few rows only) this many more rounds, each checked, for the unfinished: 82% in all
# CPU: the interior point stops to polish at these iteration counts (hard, soft); the last one's
# results are final. Few rows (3 agents, K = 6): ~99.7% pass at 5. Many (10 agents, K = 90): none
# does at 5, 60-95% at 8-10, the rest by 12-16, so an early stop there is a wasted polish.
FEW_ROWS = 12
CHECKPOINTS_FEW_ROWS = ((5, 8, IPM_ITERS), (5, 10, 16, IPM_ITERS_SOFT))
CHECKPOINTS_MANY_ROWS = ((10, IPM_ITERS), (12, 16, IPM_ITERS_SOFT))
FAST_IPM_ITERS = 5  # up to this iteration the interior point solves by explicit inverses
FAST_PDAS_ROUNDS = 1  # polish rounds at a checkpoint before the last
REFINE_STEPS = 3
SOFT_EPS0 = 0.1
MU_MIN = 1e-15  # an instance whose complementarity gap is below this stops moving
REG = 1e-7  # regularization of the polish's KKT system; refinement removes its bias
KKT_TOL = 1e-9  # tolerance of the optimality check, in the units of unit-norm rows
TIGHT_TOL = 1e-12  # a coordinate with high - low <= this is fixed at low
STEP_TO_BOUNDARY = 0.99
S0_MIN = 1.0  # hard start: slacks below this start here, with a primal residual

_F64 = torch.float64


def _mv(G: Tensor, v: Tensor) -> Tensor:
    """Batched G @ v: [B, K, n], [B, n] -> [B, K]."""
    return torch.bmm(G, v.unsqueeze(-1)).squeeze(-1)


def _mtv(G: Tensor, v: Tensor) -> Tensor:
    """Batched G^T @ v: [B, K, n], [B, K] -> [B, n]."""
    return torch.bmm(v.unsqueeze(-2), G).squeeze(-2)


def _row_norms(G: Tensor) -> Tensor:
    """Row norms [B, K], with 1 for zero rows so that dividing by them is harmless."""
    norms = torch.linalg.vector_norm(G, dim=-1)
    return torch.where(norms > 0, norms, torch.ones_like(norms))


# --------------------------------------------------------------------------- small dense algebra

SMALL_N = 8  # up to this action size, the fast pass solves its SPD systems by an explicit batched inverse


class _SPD:
    """A batch of SPD matrices [B, n, n], factored once, solved many times (no error raised; no sync).

    With ``inverse`` small ones keep an explicit inverse (one batched LAPACK call; each
    solve is then one batched matrix-vector product: faster, less accurate when ``M`` is
    ill-conditioned, as late in an interior point), else a Cholesky factor.
    """

    def __init__(self, M: Tensor, inverse: bool = False):
        self.small = M.shape[-1] <= SMALL_N and inverse
        self.F = torch.linalg.inv_ex(M)[0] if self.small else torch.linalg.cholesky_ex(M)[0]

    def solve(self, b: Tensor) -> Tensor:
        """Solve M x = b for b [B, n]."""
        if self.small:
            return (self.F @ b.unsqueeze(-1)).squeeze(-1)
        return torch.cholesky_solve(b.unsqueeze(-1), self.F).squeeze(-1)


# --------------------------------------------------------------------------- interior point


class _InteriorPoint:
    """Mehrotra predictor-corrector on the normalized problem, all constraints stacked; resumable.

    The problem is normalized first: coordinates with a tight box are substituted, rows
    scaled to unit norm. Constraints ``C x + s = d``, ``s >= 0``, duals ``z >= 0``, in blocks:
    ``G a - eps + s = h`` (``eps`` only when soft), ``-eps + s = 0`` (soft),
    ``-a + s = -lo``, ``a + s = hi`` (where the bound exists). Every block but the
    first starts primal feasible, and a Newton step keeps a linear residual at
    ``(1 - alpha)`` times itself, so only the first block's residual is carried, and
    it is updated by that factor. The soft ``eps`` are eliminated from each Newton
    system in closed form (their block is diagonal), and so is the box (a diagonal
    term), so one n x n SPD matrix is factored per iteration.

    ``run(iters)`` continues the iterations, ``keep(idx)`` narrows the state to some
    instances (those a polish has not finished), ``classification()`` reads the current
    point as a classification and row multipliers in the original problem's units.
    """

    def __init__(self, a0, G, h, lo, hi, tight, *, soft: bool, rho: float):
        self.orig = (G, h, lo, hi, tight)  # what classification() reads
        self.soft, self.rho = soft, rho
        self.fixed_val = torch.where(tight, lo, torch.zeros_like(a0)) if lo is not None else torch.zeros_like(a0)
        Gw = G * (~tight).to(_F64).unsqueeze(-2)
        self.norms = _row_norms(Gw)
        Gn, hn = Gw / self.norms.unsqueeze(-1), (h - _mv(G, self.fixed_val)) / self.norms
        a0n = torch.where(tight, torch.zeros_like(a0), a0)
        lon = torch.where(tight, -torch.ones_like(a0), lo) if lo is not None else None
        hin = torch.where(tight, torch.ones_like(a0), hi) if hi is not None else None
        self.half_rho = rho * self.norms / 2  # the penalty of a row scaled by 1/norm scales by norm
        self.problem = [a0n, Gn, hn, lon, hin]
        B, K, n = Gn.shape
        self.o2 = K
        self.o3 = self.o2 + (K if soft else 0)
        self.o4 = self.o3 + (n if lon is not None else 0)
        self.m = self.o4 + (n if hin is not None else 0)
        self._start()

    def _start(self):
        a0, G, h, lo, hi = self.problem
        o2, o3, o4, m = self.o2, self.o3, self.o4, self.m
        B = a0.shape[0]
        if lo is not None and hi is not None:
            a = lo + (hi - lo) * ((a0 - lo) / (hi - lo)).clamp(0.1, 0.9)
        elif lo is not None:
            a = torch.maximum(a0, lo + 0.1)
        elif hi is not None:
            a = torch.minimum(a0, hi - 0.1)
        else:
            a = a0.clone()
        sz = torch.ones(B, 2 * m, dtype=a0.dtype, device=a0.device)  # [s | z]
        s, z = sz[:, :m], sz[:, m:]
        rp = torch.zeros(B, m, dtype=a0.dtype, device=a0.device)
        if self.soft:
            # Primal-feasible start on the rows: eps at the positive part of the violation plus
            # SOFT_EPS0, each row slack at eps - violation (>= SOFT_EPS0), both multipliers of a
            # row at a quarter of its cap (so z_r + z_e = rho/2: the eps stationarity holds).
            # A start with a row residual lets Mehrotra's second-order term blow up on badly
            # infeasible problems (many rows penalized at a large rho).
            viol = _mv(G, a) - h
            eps = viol.clamp(min=0) + SOFT_EPS0
            z[:, :o2] = self.half_rho / 2
            z[:, o2:o3] = self.half_rho / 2
            s[:, o2:o3] = eps
            s[:, :o2] = eps - viol
        else:
            # Each row slack starts at its gap where that is >= S0_MIN (no residual there), else
            # at S0_MIN with the difference carried as the primal residual.
            gap = h - _mv(G, a)
            s[:, :o2] = gap.clamp(min=S0_MIN)
            rp[:, :o2] = s[:, :o2] - gap  # the primal residual C x + s - d
        # Box slacks start at their gap where it is >= 1 (hard) or at 1 (soft).
        if lo is not None:
            s[:, o3:o4] = 1.0 if self.soft else (a - lo).clamp(min=S0_MIN)
            rp[:, o3:o4] = s[:, o3:o4] - (a - lo)
        if hi is not None:
            s[:, o4:m] = 1.0 if self.soft else (hi - a).clamp(min=S0_MIN)
            rp[:, o4:m] = s[:, o4:m] - (hi - a)
        self.a, self.sz, self.rp = a, sz, rp

    def keep(self, idx: Tensor) -> None:
        """Narrow every per-instance tensor to the instances ``idx``."""
        self.orig, self.problem = _pick(self.orig, idx), _pick(self.problem, idx)
        self.fixed_val, self.norms, self.half_rho = _pick((self.fixed_val, self.norms, self.half_rho), idx)
        self.a, self.sz, self.rp = _pick((self.a, self.sz, self.rp), idx)

    def classification(self) -> tuple["_State", Tensor]:
        """The current point's classification and row multipliers, in the original units."""
        G, h, lo, hi, tight = self.orig
        z = self.sz[:, self.m:]
        box = torch.zeros_like(self.a)
        if lo is not None:
            box = box - z[:, self.o3:self.o4]
        if hi is not None:
            box = box + z[:, self.o4:self.m]
        a = torch.where(tight, self.fixed_val, self.a)
        nu = z[:, :self.o2] / self.norms
        return _classify(a, nu, box, G, h, lo, hi, tight, self.rho if self.soft else 0.0, self.soft), nu

    def run(self, iters: int, inverse: bool = False) -> None:
        """``iters`` more iterations; ``inverse``: solve by explicit inverses (early iterations only:
        late ones are ill-conditioned)."""
        a0, G, h, lo, hi = self.problem
        o2, o3, o4, m, soft, half_rho = self.o2, self.o3, self.o4, self.m, self.soft, self.half_rho
        has_lo, has_hi = lo is not None, hi is not None
        B = a0.shape[0]
        a, sz, rp = self.a, self.sz, self.rp
        s, z = sz[:, :m], sz[:, m:]
        for _ in range(iters):
            W = z / s
            sz_prod = s * z
            mu = sz_prod.mean(-1, keepdim=True)
            w1 = W[:, :o2]
            if soft:
                w2 = W[:, o2:o3]
                inv12 = 1.0 / (w1 + w2)
                f = w1 * inv12
                weff = w2 * f
            else:
                weff = w1
            if has_lo and has_hi:
                dbox = W[:, o3:o4] + W[:, o4:m] + 1.0
            elif has_lo:
                dbox = W[:, o3:o4] + 1.0
            elif has_hi:
                dbox = W[:, o4:m] + 1.0
            else:
                dbox = 1.0
            dbox = dbox if torch.is_tensor(dbox) else torch.full_like(a, dbox)
            M = torch.baddbmm(torch.diag_embed(dbox), G.transpose(1, 2), weff.unsqueeze(-1) * G)  # diag + G^T W G
            fac = _SPD(M, inverse)
            d = a0 - a
            Wrp = W * rp

            def newton(y):
                """The step for the complementarity target making ``z + q = y`` (``q`` the dz before the C dx term)."""
                yr = y[:, :o2]
                if soft:
                    rhs_e = yr + y[:, o2:o3] - half_rho
                    yr = yr - f * rhs_e
                rhs = torch.baddbmm(d.unsqueeze(-2), yr.unsqueeze(-2), G, alpha=-1.0).squeeze(-2)  # d - G^T yr
                if has_lo and has_hi:
                    rhs = rhs + (y[:, o3:o4] - y[:, o4:m])
                elif has_lo:
                    rhs = rhs + y[:, o3:o4]
                elif has_hi:
                    rhs = rhs - y[:, o4:m]
                da = fac.solve(rhs)
                Gda = _mv(G, da)
                # u = -C [da; de]; ds = u - rp, dz = y - z - W u.
                if soft:
                    de = (rhs_e + w1 * Gda) * inv12
                    parts = [de - Gda, de]
                else:
                    parts = [-Gda]
                if has_lo:
                    parts.append(da)
                if has_hi:
                    parts.append(-da)
                u = torch.cat(parts, -1)
                return da, torch.cat([u - rp, y - z - W * u], -1)

            def max_step(dsz):
                """Largest primal and dual steps in (0, 1] keeping s, z >= 0: [B, 2, 1]."""
                worst = (dsz / sz).view(B, 2, m).amin(-1, keepdim=True)
                return -1.0 / worst.clamp(max=-1.0)

            _, dsz = newton(Wrp)
            alpha = max_step(dsz)
            v = torch.addcmul(sz.view(B, 2, m), alpha, dsz.view(B, 2, m))
            mu_aff = (v[:, 0] * v[:, 1]).mean(-1, keepdim=True)
            sigma = (mu_aff / mu).clamp(0, 1) ** 3
            da, dsz2 = newton(torch.addcmul(sigma * mu, dsz[:, :m], dsz[:, m:], value=-1.0) / s + Wrp)
            alpha = STEP_TO_BOUNDARY * max_step(dsz2)
            # Converged or broken instances stop moving: no NaN can arise from a vanishing slack.
            alpha = torch.where((mu > MU_MIN).unsqueeze(-1) & torch.isfinite(alpha), alpha, torch.zeros_like(alpha))
            sz.view(B, 2, m).addcmul_(alpha, torch.nan_to_num(dsz2, nan=0.0, posinf=0.0, neginf=0.0).view(B, 2, m))
            alpha_p = alpha[:, 0]
            a = torch.addcmul(a, alpha_p, torch.nan_to_num(da, nan=0.0, posinf=0.0, neginf=0.0))
            rp = rp * (1 - alpha_p)
        self.a, self.rp = a, rp


# --------------------------------------------------------------------------- exact polish


class _State:
    """A classification: rows active / penalized (bool [B, K]), coordinates at low / at high (bool [B, n])."""

    def __init__(self, active, penalized, at_lo, at_hi):
        self.active, self.penalized, self.at_lo, self.at_hi = active, penalized, at_lo, at_hi

    def pick(self, idx: Tensor) -> "_State":
        return _State(self.active[idx], self.penalized[idx], self.at_lo[idx], self.at_hi[idx])


def _classify(a, lam, beta, G, h, lo, hi, tight, rho, soft: bool) -> _State:
    """Primal-dual active-set rule: y = multiplier + violation, in unit-norm row units.

    Rows: y <= 0 inactive, 0 < y < rho/2 active, y >= rho/2 penalized (soft only).
    Coordinates: a + beta above high -> at high, below low -> at low; tight -> at low.
    """
    norms = _row_norms(G)
    y = lam * norms + (_mv(G, a) - h) / norms
    cap = rho / 2 * norms
    if soft:
        active, penalized = (y > 0) & (y < cap), y >= cap
    else:
        active, penalized = y > 0, torch.zeros_like(y, dtype=torch.bool)
    zc = a + beta
    at_hi = (zc > hi) if hi is not None else torch.zeros_like(a, dtype=torch.bool)
    at_lo = (zc < lo) if lo is not None else torch.zeros_like(a, dtype=torch.bool)
    at_lo = (at_lo & ~at_hi) | tight
    at_hi = at_hi & ~tight
    return _State(active, penalized, at_lo, at_hi)


def _bound_values(at_lo, at_hi, lo, hi):
    """Values of fixed coordinates [B, n] (0 where free)."""
    bnd = torch.zeros_like(at_lo, dtype=_F64)
    if lo is not None:
        bnd = torch.where(at_lo, lo, bnd)
    if hi is not None:
        bnd = torch.where(at_hi, hi, bnd)
    return bnd


def _refine(Minv, Gn, a0f, rn, nu):
    """Iterative refinement of min 1/2||x - a0f||^2 s.t. Gn x = rn (rows of Gn zero where inactive).

    Newton steps on the KKT system regularized by ``REG`` (``[I Gn^T; Gn -REG I]``), with
    residuals computed from the unregularized one: the fixed point is the exact solution,
    and a rank-deficient ``Gn`` (dependent active rows) only leaves the multipliers
    non-unique, not the solution.
    """
    # Column vectors throughout ([B, n, 1], [B, K, 1]): each step is seven batched ops.
    GnT = Gn.transpose(1, 2)
    neg_Minv = -Minv
    a0f, rn, nu = a0f.unsqueeze(-1), rn.unsqueeze(-1), nu.unsqueeze(-1)
    x = torch.baddbmm(a0f, GnT, nu, alpha=-1.0)
    for _ in range(REFINE_STEPS):
        rp = torch.baddbmm(rn, Gn, x, beta=-1.0)  # Gn x - rn
        w = torch.add(nu, rp, alpha=1.0 / REG)
        dx = torch.bmm(neg_Minv, torch.baddbmm(x - a0f, GnT, w))  # -M^-1 (rd + Gn^T rp / REG)
        nu = torch.baddbmm(w, Gn, dx, alpha=1.0 / REG)  # nu + (Gn dx + rp) / REG
        x = x + dx
    return x.squeeze(-1), nu.squeeze(-1)


def _equality_solve(a0, G, h, lo, hi, st: _State, rho: float, nu0: Tensor):
    """Exact solution of the projection with the classification ``st`` held as equalities.

    Returns ``(a, nu, beta, aux)``: the point [B, n], the multipliers of the rows in the
    original row scale [B, K] (rho/2 on penalized rows, 0 on inactive ones), the signed
    box multipliers [B, n] (0 on free coordinates up to round-off) and what the backward
    reuses.
    """
    free = (~(st.at_lo | st.at_hi)).to(_F64)
    bnd = _bound_values(st.at_lo, st.at_hi, lo, hi)
    pen = st.penalized.to(_F64)
    a0e = torch.baddbmm(a0.unsqueeze(-2), pen.unsqueeze(-2), G, alpha=-rho / 2).squeeze(-2) if rho else a0
    Gf = G * free.unsqueeze(-2)
    free_norms = torch.linalg.vector_norm(Gf, dim=-1)
    active = st.active & (free_norms > 0)  # a row with no free coordinate left cannot be an equality
    scale = torch.where(active, free_norms, torch.inf).reciprocal()  # 0 on the other rows
    Gn = Gf * scale.unsqueeze(-1)
    rn = (h - _mv(G, bnd)) * scale
    n = a0.shape[-1]
    eye = torch.eye(n, dtype=_F64, device=a0.device)
    M = torch.baddbmm(eye, Gn.transpose(1, 2), Gn, alpha=1.0 / REG)  # I + Gn^T Gn / REG
    if n <= SMALL_N:
        Minv = torch.linalg.inv_ex(M)[0]
    else:
        Minv = torch.cholesky_inverse(torch.linalg.cholesky_ex(M)[0])
    nun0 = torch.where(active, torch.nan_to_num(nu0) * free_norms, 0.0)
    x, nun = _refine(Minv, Gn, a0e * free, rn, nun0)
    a = torch.addcmul(bnd, x, free)
    nu = nun * scale + rho / 2 * pen if rho else nun * scale
    beta = a0 - a - _mtv(G, nu)
    aux = (Minv, Gn, scale, free, active, pen)
    return a, nu, beta, aux


class _ActiveSetProjection(torch.autograd.Function):
    """The polish's last equality solve, with the KKT system's implicit derivative as backward."""

    @staticmethod
    def forward(ctx, a0, G, h, lo, hi, st, rho, nu0):
        a, nu, beta, aux = _equality_solve(a0, G, h, lo, hi, st, rho, nu0)
        Minv, Gn, scale, free, active, pen = aux
        ctx.save_for_backward(Minv, Gn, scale, free, active, pen, a, nu, G)
        ctx.rho = rho
        ctx.box = (st.at_lo, st.at_hi)
        ctx.mark_non_differentiable(nu, beta)
        return a, nu, beta

    @staticmethod
    def backward(ctx, grad_a, _grad_nu, _grad_beta):
        Minv, Gn, scale, free, active, pen, a, nu, G = ctx.saved_tensors
        # Adjoint system [I C^T; C 0] [w_a; w_nu] = [grad_a; 0], C = active rows + fixed coordinates:
        # w_a is grad_a projected onto the null space of C, w_nu its multipliers.
        g = torch.nan_to_num(grad_a)
        zeros = torch.zeros_like(scale)
        w_free, w_nun = _refine(Minv, Gn, g * free, zeros, zeros)
        w_a = w_free * free
        w_nu = w_nun * scale
        nu_act = nu * active.to(_F64)
        grad_a0 = w_a
        grad_h = w_nu
        grad_G = -(nu_act.unsqueeze(-1) * w_a.unsqueeze(-2) + w_nu.unsqueeze(-1) * a.unsqueeze(-2))
        grad_G = grad_G - ctx.rho / 2 * pen.unsqueeze(-1) * w_a.unsqueeze(-2)
        w_box = (g - _mtv(G, w_nu)) * (1 - free)
        at_lo, at_hi = ctx.box
        grad_lo = torch.where(at_lo, w_box, torch.zeros_like(w_box)) if ctx.needs_input_grad[3] else None
        grad_hi = torch.where(at_hi, w_box, torch.zeros_like(w_box)) if ctx.needs_input_grad[4] else None
        return grad_a0, grad_G, grad_h, grad_lo, grad_hi, None, None, None


# --------------------------------------------------------------------------- entry point


def _kkt_ok(a, nu, beta, G, h, lo, hi, tight, st: _State, rho: float, soft: bool) -> Tensor:
    """Per-instance check that (a, nu, beta) satisfies the projection's KKT conditions to ``KKT_TOL``."""
    norms = _row_norms(G)
    viol = (_mv(G, a) - h) / norms
    lam = nu * norms
    tol = KKT_TOL
    inactive = ~st.active & ~st.penalized
    ok_rows = torch.where(inactive, viol <= tol, torch.ones_like(viol, dtype=torch.bool))
    ok_rows &= torch.where(st.active, (viol.abs() <= tol) & (lam >= -tol), torch.ones_like(ok_rows))
    if soft:
        ok_rows &= torch.where(st.active, lam <= rho / 2 * norms + tol, torch.ones_like(ok_rows))
        ok_rows &= torch.where(st.penalized, viol >= -tol, torch.ones_like(ok_rows))
    free = ~(st.at_lo | st.at_hi)
    ok_box = torch.where(free, beta.abs() <= tol, torch.ones_like(free))
    if lo is not None:
        ok_box &= torch.where(free, a >= lo - tol, torch.ones_like(free))
        ok_box &= torch.where(st.at_lo & ~tight, beta <= tol, torch.ones_like(free))
    if hi is not None:
        ok_box &= torch.where(free, a <= hi + tol, torch.ones_like(free))
        ok_box &= torch.where(st.at_hi, beta >= -tol, torch.ones_like(free))
    return ok_rows.all(-1) & ok_box.all(-1)


def _cold_start(a0, G, h, lo, hi, tight, *, soft: bool, rho: float):
    """The classification of the clipped action (violated rows active, clipped coordinates fixed)
    and zero row multipliers."""
    with torch.no_grad():
        a0, G, h, lo, hi = _detach_all(a0, G, h, lo, hi)
        a = clip_to_box(a0, lo, hi)
        nu = torch.zeros_like(h)
        return _classify(a, nu, a0 - a, G, h, lo, hi, tight, rho if soft else 0.0, soft), nu


def _reclassify(solved, G, h, lo, hi, tight, *, soft: bool, rho: float):
    """The primal-dual active-set update of a solve's ``(a, nu, beta, st)``: the next round's start."""
    a, nu, beta, st = solved
    with torch.no_grad():
        a, nu, beta, G, h, lo, hi = _detach_all(a, nu, beta, G, h, lo, hi)
        return _classify(a, nu * (st.active | st.penalized), beta, G, h, lo, hi, tight,
                         rho if soft else 0.0, soft), nu


def _polish(a0, G, h, lo, hi, tight, st: _State, nu: Tensor, *, soft: bool, rho: float, rounds: int):
    """From the classification ``st`` (row multipliers ``nu``), ``rounds`` no-grad active-set rounds,
    then the differentiable solve: returns ``(a, nu, beta, st)``, ``a`` before the box clip."""
    rho_eff = rho if soft else 0.0
    with torch.no_grad():
        a0d, Gd, hd, lod, hid = _detach_all(a0, G, h, lo, hi)
        for _ in range(rounds):
            a_p, nu, beta, _ = _equality_solve(a0d, Gd, hd, lod, hid, st, rho_eff, nu)
            st, nu = _reclassify((a_p, nu, beta, st), Gd, hd, lod, hid, tight, soft=soft, rho=rho)
    if torch.is_grad_enabled() and any(x is not None and x.requires_grad for x in (a0, G, h, lo, hi)):
        a, nu, beta = _ActiveSetProjection.apply(a0, G, h, lo, hi, st, rho_eff, nu)
    else:  # the same solve without the autograd.Function's cost (a collector's case)
        a, nu, beta, _ = _equality_solve(a0, G, h, lo, hi, st, rho_eff, nu)
    return a, nu, beta, st


def _merge(full: Tensor | None, idx: Tensor | None, part: Tensor) -> Tensor:
    """``full`` with rows ``idx`` replaced by ``part`` (differentiable in both); ``part`` if no ``idx``."""
    return part if idx is None else full.index_put((idx,), part)


class _Result:
    """The batch's solution, assembled from the stages that solved parts of it."""

    def __init__(self):
        self.a = None
        self.fields = [None] * 4

    def add(self, idx, solved, inputs, soft: bool, rho: float, check: bool):
        """Write a stage's ``(a, nu, beta, st)`` for the instances ``idx`` (None: all) solved from
        ``inputs``; with ``check``, return the positions (within the stage) of those failing the
        KKT check, or None if none fails."""
        a, nu, beta, st = solved
        self.a = _merge(self.a, idx, a)
        self.fields = [_merge(f, idx, x) for f, x in zip(self.fields, (st.active, st.penalized, st.at_lo, st.at_hi))]
        if not check:
            return None
        with torch.no_grad():
            ok = _kkt_ok(*_detach_all(a, nu, beta, *inputs[1:5]), inputs[5], st, rho if soft else 0.0, soft)
        if bool(ok.all()):
            return None
        return (~ok).nonzero().squeeze(1)


def _solve_full(action, G, h, *, soft, rho, low, high):
    """Solve in float64; returns (action, slack, infeasible), action and slack in float64.

    On the CPU, stages run in turn, each on the instances whose result failed the KKT check
    before: the clipped action's classification, polished; (few rows) one more active-set
    round; then the interior point, polished at each of its checkpoints; the last
    checkpoint's results are final. Elsewhere the full interior point and polish run for all.
    """
    a0 = action.to(_F64)
    G64, h64 = G.to(_F64), h.to(_F64)
    lo = low.to(_F64) if low is not None else None
    hi = high.to(_F64) if high is not None else None
    batch, k = h.shape
    if k == 0:  # no rows: the projection is the clip to the box
        none = torch.zeros(batch, dtype=torch.bool, device=action.device)
        return clip_to_box(a0, lo, hi), h64, none
    if lo is not None and hi is not None:
        tight = (hi.detach() - lo.detach()) <= TIGHT_TOL
    else:
        tight = torch.zeros_like(a0, dtype=torch.bool)
    result = _Result()
    inputs = (a0, G64, h64, lo, hi, tight)
    if a0.device.type not in CASCADE_DEVICES:
        # The full interior point for all: selecting unfinished instances would be a host-device sync.
        ipm = _InteriorPoint(*_detach_all(*inputs[:5]), tight, soft=soft, rho=rho)
        ipm.run(IPM_ITERS_SOFT if soft else IPM_ITERS)
        result.add(None, _polish(*inputs, *ipm.classification(), soft=soft, rho=rho, rounds=PDAS_ROUNDS),
                   inputs, soft, rho, check=False)
    else:
        # The clipped action's classification first, then one more round; the instances these do
        # not solve go to the interior point, which stops at each checkpoint to polish, and goes
        # on with the unfinished.
        solved = _polish(*inputs, *_cold_start(*inputs, soft=soft, rho=rho), soft=soft, rho=rho,
                         rounds=COLD_PDAS_ROUNDS)
        failed = result.add(None, solved, inputs, soft, rho, check=True)
        idx = failed  # the global indices of the unfinished instances
        for _ in range(RETRY_PDAS_ROUNDS if k <= FEW_ROWS else 0):  # more rounds for the unfinished, each checked
            if idx is None:
                break
            inputs = _pick(inputs, failed)
            solved = (*_pick(solved[:3], failed), solved[3].pick(failed))
            solved = _polish(*inputs, *_reclassify(solved, *inputs[1:], soft=soft, rho=rho), soft=soft, rho=rho,
                             rounds=0)
            failed = result.add(idx, solved, inputs, soft, rho, check=True)
            idx = idx[failed] if failed is not None else None
        if idx is not None:
            inputs = _pick(inputs, failed)
            ipm = _InteriorPoint(*_detach_all(*inputs[:5]), inputs[5], soft=soft, rho=rho)
            done = 0
            checkpoints = (CHECKPOINTS_FEW_ROWS if k <= FEW_ROWS else CHECKPOINTS_MANY_ROWS)[int(soft)]
            for number, checkpoint in enumerate(checkpoints):
                last = number == len(checkpoints) - 1
                ipm.run(checkpoint - done, inverse=checkpoint <= FAST_IPM_ITERS)
                done = checkpoint
                solved = _polish(*inputs, *ipm.classification(), soft=soft, rho=rho,
                                 rounds=PDAS_ROUNDS if last else FAST_PDAS_ROUNDS)
                failed = result.add(idx, solved, inputs, soft, rho, check=not last)
                if failed is None or last:
                    break
                ipm.keep(failed)
                idx = idx[failed]
                inputs = _pick(inputs, failed)
    a, st = result.a, _State(*result.fields)
    safe = clip_to_box(a, lo, hi)
    if soft:
        slack = torch.where(st.penalized, (_mv(G64, safe) - h64).clamp(min=0), torch.zeros_like(h64))
        # Checked like every backend's answer: a violated unpenalized row means not solved.
        infeasible = ~rows_satisfied(G64, h64, safe, slack)
        fallback = clip_to_box(a0, lo, hi)
        safe = torch.where(infeasible[:, None], fallback, safe)
        slack = torch.where(infeasible[:, None], (_mv(G64, fallback) - h64).clamp(min=0).detach(), slack)
    else:
        slack = torch.zeros_like(h64)
        infeasible = ~rows_satisfied(G64, h64, safe)
        safe = torch.where(infeasible[:, None], clip_to_box(a0, lo, hi), safe)
    return safe, slack, infeasible


def _detach(x):
    return x.detach() if x is not None else None


def _pick(xs, idx: Tensor) -> tuple:
    """Rows ``idx`` of each tensor in ``xs`` (None stays None)."""
    return tuple(x[idx] if x is not None else None for x in xs)


def _detach_all(*xs):
    return tuple(_detach(x) for x in xs)


def solve(action: Tensor, G: Tensor, h: Tensor, *, soft: bool, rho: float, low, high) -> Projection:
    """The projection of ``action`` (see :func:`safe_torchrl.safety.project`), batched, in float64.

    Returns the caller's dtype; differentiable in ``action``, ``G``, ``h``, ``low``, ``high``.
    """
    safe, slack, infeasible = _solve_full(action, G, h, soft=soft, rho=rho, low=low, high=high)
    return Projection(safe.to(action.dtype), slack.to(action.dtype), infeasible)
