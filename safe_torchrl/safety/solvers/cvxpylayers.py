"""Projection backend on cvxpylayers: the general, slow, reference backend.

The problem is built once per (n, K, soft, box, rho) and cached. Hard problems
get a batched phase-1 feasibility check first (min t s.t. G a - h <= t, box),
because a single infeasible instance makes the whole cvxpylayers batch raise;
infeasible instances are replaced by a trivially feasible stand-in problem,
solved with the rest, and then given their clipped unprojected action. Should the
batch still fail, instances are solved one by one and the failures flagged.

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

from safe_torchrl.safety.solvers.result import FEASIBILITY_TOL, Projection, clip_to_box, rows_satisfied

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
    infeasible = torch.zeros(batch, dtype=torch.bool, device=action.device)
    h_solve = h_unit
    if not soft:
        infeasible = _infeasible(G_unit, h_unit, lowd, highd).to(action.device)
        if infeasible.any():
            # A feasible stand-in (the clipped action satisfies it) keeps the batch solvable.
            stand_in = torch.einsum("bkn,bn->bk", G_unit, fallback).detach() + 1.0
            h_solve = torch.where(infeasible[:, None], stand_in, h_unit)
    params = [a0 / scale[:, None], 1.0 / scale, G_unit, h_solve]
    if soft:
        params.append(rho * norms / scale[:, None])
    params += _bounds(lowd, highd)
    try:
        out = _solve_layer(layer, params)
    except Exception:  # noqa: BLE001 - any solver failure is handled per instance
        out, failed = _solve_one_by_one(layer, params, soft, k)
        infeasible = infeasible | failed.to(action.device)
    safe = clip_to_box(out[0], lowd, highd)
    slack = (out[1].clamp_min(0.0) * norms if soft
             else torch.zeros(batch, k, dtype=torch.float64, device=action.device))
    # The answer is checked like the batched backend's: an instance whose result is not
    # finite or violates its rows (the slack included) is flagged as not solved.
    unsolved = ~rows_satisfied(Gd, hd, torch.nan_to_num(safe, nan=float("inf")), slack if soft else None)
    infeasible = infeasible | unsolved | ~torch.isfinite(slack).all(-1)
    safe = torch.where(infeasible[:, None], fallback, safe)
    if soft:  # a flagged soft instance keeps the box's clip, with the slack that makes its rows hold
        fallback_slack = (torch.einsum("bkn,bn->bk", Gd, fallback) - hd).clamp_min(0.0)
        slack = torch.where(infeasible[:, None], fallback_slack.detach(), slack)
    return Projection(safe.to(dtype), slack.to(dtype), infeasible)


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
