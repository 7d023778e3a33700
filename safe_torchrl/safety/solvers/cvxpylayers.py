"""Projection backend on cvxpylayers: the general, slow, reference backend.

The problem is built once per (n, K, soft, box, rho) and cached. Hard problems
get a batched phase-1 feasibility check first (min t s.t. G a - h <= t, box),
because a single infeasible instance makes the whole cvxpylayers batch raise;
infeasible instances are replaced by a trivially feasible stand-in problem,
solved with the rest, and then given their clipped unprojected action. Should the
batch still fail, instances are solved one by one and the failures flagged.
"""
from __future__ import annotations

import functools
import warnings

import cvxpy as cp
import torch
from cvxpylayers.torch import CvxpyLayer
from torch import Tensor

from safe_torchrl.safety.projection import Projection, clip_to_box

SOLVER = None  # diffcp, which solves with the method in SOLVER_ARGS
SOLVER_ARGS = {"solve_method": "Clarabel", "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-8}
FEASIBILITY_TOL = 1e-7


def _box_params(n: int, box_low: bool, box_high: bool):
    low = cp.Parameter(n) if box_low else None
    high = cp.Parameter(n) if box_high else None
    return low, high


@functools.lru_cache(maxsize=64)
def _projection_layer(n: int, k: int, soft: bool, box_low: bool, box_high: bool, rho: float) -> CvxpyLayer:
    a = cp.Variable(n)
    a0, G, h = cp.Parameter(n), cp.Parameter((k, n)), cp.Parameter(k)
    low, high = _box_params(n, box_low, box_high)
    box = ([a >= low] if box_low else []) + ([a <= high] if box_high else [])
    if soft:
        eps = cp.Variable(k)
        objective = cp.sum_squares(a - a0) + rho * cp.sum(eps)
        constraints = [G @ a <= h + eps, eps >= 0] + box
        variables = [a, eps]
    else:
        objective = cp.sum_squares(a - a0)
        constraints = [G @ a <= h] + box
        variables = [a]
    params = [a0, G, h] + [p for p in (low, high) if p is not None]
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
    layer = _projection_layer(n, k, soft, low is not None, high is not None, rho if soft else 0.0)
    fallback = clip_to_box(a0, lowd, highd)
    infeasible = torch.zeros(batch, dtype=torch.bool, device=action.device)
    if not soft:
        infeasible = _infeasible(Gd, hd, lowd, highd).to(action.device)
        if infeasible.any():
            # A feasible stand-in (the clipped action satisfies it) keeps the batch solvable.
            stand_in = torch.einsum("bkn,bn->bk", Gd, fallback).detach() + 1.0
            hd = torch.where(infeasible[:, None], stand_in, hd)
    params = [a0, Gd, hd] + _bounds(lowd, highd)
    try:
        out = _solve_layer(layer, params)
    except Exception:  # noqa: BLE001 - any solver failure is handled per instance
        out, failed = _solve_one_by_one(layer, params, soft, k)
        infeasible = infeasible | failed.to(action.device)
    safe = clip_to_box(out[0], lowd, highd)
    safe = torch.where(infeasible[:, None], fallback, safe)
    slack = out[1].clamp_min(0.0) if soft else torch.zeros(batch, k, dtype=torch.float64, device=action.device)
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
