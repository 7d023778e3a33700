"""Projection backend on cvxpylayers: the general, slow, reference backend.

The problem is built once per (n, K, soft, box, rho) and cached. Hard problems
get a batched phase-1 feasibility check first (min t s.t. G a - h <= t, box),
because a single infeasible instance makes the whole cvxpylayers batch raise;
the instances it calls infeasible are replaced by a trivially feasible stand-in
problem, solved with the rest, and given their clipped unprojected action. The batched
backend's contract holds: an instance is flagged infeasible (``Status.INFEASIBLE``) only
with a proof, a Farkas certificate from the dual LP (:func:`_certificate_layer`) checked
in closed form by :func:`~.certificate.farkas_certified`; phase 1's verdict without one,
or a solver failure, is ``Status.UNSOLVED``. Should the batch fail, instances are solved
one by one. A soft instance always has an answer: one that fails keeps the better of its
point and the clip with the slack that meets its rows (``Status.APPROXIMATE``).

Every instance is solved in an equivalent, well-scaled form: each row of
``G a <= h`` divided by its norm (the soft penalty reweighted per row so the
problem is unchanged), and the objective ``||a - a0||^2`` divided by
``s = max(1, max|a0|)``, i.e. ``||a||^2 / s - 2 (a0 / s) . a``. Without this,
actions of 1e6-1e10 or rows scaled by 1e+-30 came back wrong from Clarabel.
On ordinary problems the answers agree with a 1e-12 reference to ~1e-6 (the batched
backend: ~1e-10), as before to within a factor of 10 either way. The answer is then checked (:func:`~safe_torchrl.safety.projection.rows_satisfied`)
and an instance that fails is flagged.
"""
from __future__ import annotations

import functools
import warnings

import cvxpy as cp
import torch
from cvxpylayers.torch import CvxpyLayer
from torch import Tensor

from safe_torchrl.safety.solvers.certificate import farkas_certified
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem
from safe_torchrl.safety.solvers.result import (FEASIBILITY_TOL, Projection, Status, better_soft_point, clip_to_box,
                                                rows_satisfied)

SOLVER = None  # diffcp, which solves with the method in SOLVER_ARGS
SOLVER_ARGS = {"solve_method": "Clarabel", "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-8}


def _box_params(n: int, box_low: bool, box_high: bool):
    low = cp.Parameter(n) if box_low else None
    high = cp.Parameter(n) if box_high else None
    return low, high


@functools.lru_cache(maxsize=64)
def _projection_layer(n: int, k: int, soft: bool, box_low: bool, box_high: bool) -> CvxpyLayer:
    """Parameters (a0 / s, 1 / s, G_unit, h_unit[, row penalty weights], low, high); see the module doc."""
    a = cp.Variable(n)
    a0_scaled, inv_scale = cp.Parameter(n), cp.Parameter(nonneg=True)
    G, h = cp.Parameter((k, n)), cp.Parameter(k)
    low, high = _box_params(n, box_low, box_high)
    box = ([a >= low] if box_low else []) + ([a <= high] if box_high else [])
    # ||a - a0||^2 / s without its constant ||a0||^2 / s, which for huge actions would swamp
    # Clarabel's relative gap test (the sum_squares(a - a0) form was off by ~1 at |a0| ~ 1e8).
    objective = inv_scale * cp.sum_squares(a) - 2 * a0_scaled @ a
    if soft:
        eps, weights = cp.Variable(k), cp.Parameter(k, nonneg=True)
        objective = objective + weights @ eps
        constraints = [G @ a <= h + eps, eps >= 0] + box
        variables, params = [a, eps], [a0_scaled, inv_scale, G, h, weights]
    else:
        constraints = [G @ a <= h] + box
        variables, params = [a], [a0_scaled, inv_scale, G, h]
    params += [p for p in (low, high) if p is not None]
    problem = cp.Problem(cp.Minimize(objective), constraints)
    return CvxpyLayer(problem, parameters=params, variables=variables, solver=SOLVER, solver_args=SOLVER_ARGS)


@functools.lru_cache(maxsize=64)
def _phase1_layer(n: int, k: int, box_low: bool, box_high: bool) -> CvxpyLayer:
    a, t = cp.Variable(n), cp.Variable()
    G, h = cp.Parameter((k, n)), cp.Parameter(k)
    low, high = _box_params(n, box_low, box_high)
    box = ([a >= low] if box_low else []) + ([a <= high] if box_high else [])
    # t >= -1 keeps the LP bounded; only the sign of t* matters.
    problem = cp.Problem(cp.Minimize(t), [G @ a - h <= t, t >= -1] + box)
    params = [G, h] + [p for p in (low, high) if p is not None]
    return CvxpyLayer(problem, parameters=params, variables=[t], solver=SOLVER, solver_args=SOLVER_ARGS)


@functools.lru_cache(maxsize=64)
def _certificate_layer(n: int, k: int, box_low: bool, box_high: bool) -> CvxpyLayer:
    """The dual of phase 1: row multipliers y >= 0 (sum 1) and box multipliers p, q >= 0 with
    G^T y = p - q, minimizing h.y - low.p + high.q. A negative value is a Farkas proof that
    {G a <= h, box} is empty; the returned y is checked by :func:`farkas_certified`."""
    y = cp.Variable(k, nonneg=True)
    G, h = cp.Parameter((k, n)), cp.Parameter(k)
    low, high = _box_params(n, box_low, box_high)
    p = cp.Variable(n, nonneg=True) if box_low else None
    q = cp.Variable(n, nonneg=True) if box_high else None
    balance, objective = G.T @ y, h @ y
    if box_low:
        balance, objective = balance - p, objective - low @ p
    if box_high:
        balance, objective = balance + q, objective + high @ q
    problem = cp.Problem(cp.Minimize(objective), [balance == 0, cp.sum(y) == 1])
    params = [G, h] + [b for b in (low, high) if b is not None]
    return CvxpyLayer(problem, parameters=params, variables=[y], solver=SOLVER, solver_args=SOLVER_ARGS)


def _certified(G: Tensor, h: Tensor, low, high, candidates: Tensor) -> Tensor:
    """Per instance [B] bool: among ``candidates``, those with a checked Farkas certificate."""
    certified = torch.zeros_like(candidates)
    idx = candidates.nonzero().squeeze(1)
    if idx.numel() == 0:
        return certified
    layer = _certificate_layer(G.shape[2], G.shape[1], low is not None, high is not None)
    sub = [G[idx].detach(), h[idx].detach()] + [b[idx].detach() for b in _bounds(low, high)]
    try:
        (y,) = _solve_layer(layer, sub)
    except Exception:  # noqa: BLE001 - one by one; an instance whose LP fails has no proof
        y = torch.zeros(len(idx), G.shape[1], dtype=G.dtype)
        for i in range(len(idx)):
            try:
                y[i] = _solve_layer(layer, [x[i:i + 1] for x in sub])[0][0]
            except Exception:  # noqa: BLE001
                pass
    opt = SolverOptions()
    prob = Problem.build(torch.zeros_like(sub[0][:, 0]), sub[0], sub[1], *_box_args(sub, low, high),
                         opt.tight_tol)
    certified[idx] = farkas_certified(prob, y.to(G.dtype), opt.certificate_tol, opt.certificate_rounding)
    return certified


def _box_args(sub, low, high):
    rest = iter(sub[2:])
    return (next(rest) if low is not None else None), (next(rest) if high is not None else None)


def _bounds(low, high):
    return [b for b in (low, high) if b is not None]


def _infeasible(G: Tensor, h: Tensor, low, high) -> Tensor:
    """Per-instance flag: the hard constraint set with the box is empty."""
    layer = _phase1_layer(G.shape[2], G.shape[1], low is not None, high is not None)
    with torch.no_grad():
        params = [G.detach().double(), h.detach().double()] + [b.double() for b in _bounds(low, high)]
        (t,) = layer(*params)
    scale = 1.0 + h.detach().double().abs().amax(dim=1)
    return t.reshape(-1) > FEASIBILITY_TOL * scale


def _solve_layer(layer, params):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return layer(*params)


def solve(action: Tensor, G: Tensor, h: Tensor, *, soft: bool, rho: float, low, high) -> Projection:
    """The projection (the contract of :func:`safe_torchrl.safety.project`, ``rho`` included: against
    1/2 ||a - action||^2), on cvxpylayers."""
    rho = 2.0 * rho  # below: against ||a - a0||^2
    batch, n = action.shape
    k = G.shape[1]
    dtype = action.dtype
    a0, Gd, hd = action.double(), G.double(), h.double()
    lowd = low.double() if low is not None else None
    highd = high.double() if high is not None else None
    # The well-scaled equivalent problem (module doc): unit rows, objective divided by s.
    norms = torch.linalg.vector_norm(Gd.detach(), dim=-1)
    norms = torch.where(norms > 0, norms, torch.ones_like(norms))
    G_unit, h_unit = Gd / norms[..., None], hd / norms
    scale = a0.detach().abs().amax(-1).clamp_min(1.0)
    layer = _projection_layer(n, k, soft, low is not None, high is not None)
    fallback = clip_to_box(a0, lowd, highd)
    failed = torch.zeros(batch, dtype=torch.bool, device=action.device)  # no answer from the solver
    certified = torch.zeros_like(failed)
    h_solve = h_unit
    if not soft:
        failed = _infeasible(G_unit, h_unit, lowd, highd).to(action.device)
        if failed.any():
            certified = _certified(G_unit, h_unit, lowd, highd, failed)
            # A feasible stand-in (the clipped action satisfies it) keeps the batch solvable.
            stand_in = torch.einsum("bkn,bn->bk", G_unit, fallback).detach() + 1.0
            h_solve = torch.where(failed[:, None], stand_in, h_unit)
    params = [a0 / scale[:, None], 1.0 / scale, G_unit, h_solve]
    if soft:
        params.append(rho * norms / scale[:, None])
    params += _bounds(lowd, highd)
    try:
        out = _solve_layer(layer, params)
    except Exception:  # noqa: BLE001 - any solver failure is handled per instance
        out, one_failed = _solve_one_by_one(layer, params, soft, k)
        failed = failed | one_failed.to(action.device)
    safe = clip_to_box(out[0], lowd, highd)
    slack = (out[1].clamp_min(0.0) * norms if soft
             else torch.zeros(batch, k, dtype=torch.float64, device=action.device))
    # The answer is checked like the batched backend's: one that is not finite or violates its
    # rows (the slack included) is not solved.
    rows_ok = rows_satisfied(Gd, hd, torch.nan_to_num(safe, nan=float("inf")), slack if soft else None)
    failed = failed | ~rows_ok | ~torch.isfinite(slack).all(-1)
    if soft:
        return _soft_answer(a0, Gd, hd, safe, slack, fallback, failed, rho, dtype)
    status = torch.where(certified, int(Status.INFEASIBLE),
                         torch.where(failed, int(Status.UNSOLVED), int(Status.SOLVED))).to(torch.int8)
    safe = torch.where(failed[:, None], fallback, safe)
    return Projection(safe.to(dtype), slack.to(dtype), certified, status)


def _soft_answer(a0, G, h, safe, slack, fallback, failed, rho, dtype) -> Projection:
    """A soft instance without a checked answer keeps the better of its point and the clip
    (:func:`~.result.better_soft_point`), as ``APPROXIMATE``."""
    answer, slack = better_soft_point(a0, G, h, safe, slack, fallback, failed, rho)
    status = torch.where(failed, int(Status.APPROXIMATE), int(Status.SOLVED)).to(torch.int8)
    return Projection(answer.to(dtype), slack.to(dtype), torch.zeros_like(failed), status)


def _solve_one_by_one(layer, params, soft: bool, k: int):
    """Solve each instance alone; the ones that fail get zeros and a flag."""
    batch = params[0].shape[0]
    actions, slacks, failed = [], [], []
    for i in range(batch):
        try:
            out = _solve_layer(layer, [p[i : i + 1] for p in params])
            actions.append(out[0])
            slacks.append(out[1] if soft else params[0].new_zeros(1, k))
            failed.append(False)
        except Exception:  # noqa: BLE001
            actions.append(params[0][i : i + 1] * 0)
            slacks.append(params[0].new_zeros(1, k))
            failed.append(True)
    return (torch.cat(actions), torch.cat(slacks)), torch.tensor(failed)
