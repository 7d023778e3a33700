"""Exactness of the batched projection backend (``solver="batched"``).

References:
- an exhaustive one, independent of the solver: every classification of every row
  (inactive / active / penalized) and coordinate (free / at low / at high) is tried as
  an equality QP solved by numpy's pseudo-inverse; the unique one that satisfies the
  KKT conditions is the answer, and a hard problem none of whose classifications
  does is infeasible. Exponential, so it runs on small problems (n <= 3, K <= 4), of
  which there are more than 10,000, degenerate ones included;
- cvxpy with CLARABEL at tight tolerances on problems of the real sizes (3 and 10
  agents), its active set then solved exactly by numpy and its KKT conditions checked;
- the cvxpylayers backend, on a small set, at its own accuracy.

Problems are built so that the feasibility margin of a hard problem is known by
construction (>= MARGIN), never razor-thin: infeasibility is decided by a margin of
at least 1e-3, far above the solvers' tolerances.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from safe_torchrl.safety import project

RHO = 1000.0
MARGIN = 1e-3
TOL = 1e-8


# --------------------------------------------------------------------------- problems


def make_problems(rng: np.random.Generator, batch: int, n: int, k: int, *, degenerate: bool = True,
                  infeasible_share: float = 0.2):
    """Random projection problems with a known hard-feasibility status.

    Each instance gets a point ``p`` in its box and rows with ``h_i - G_i p >= MARGIN``
    (so the hard problem is feasible with margin). Where ``degenerate``, each instance
    also gets one of: a duplicate row, a parallel row, an anti-parallel row (a slab
    around ``p``), a zero row with ``h >= 0``; rows scaled by 1e-2..1e2; tight box
    coordinates (``low == high``); random boxes. A share of the instances is made
    infeasible by a contradicting pair ``g a <= g p, -c g a <= -c g p - m`` or a zero
    row with ``h = -m`` (``m >= MARGIN``). Returns float64 arrays
    ``(a0, G, h, low, high, infeasible)``.
    """
    low, high = -np.ones((batch, n)), np.ones((batch, n))
    if degenerate:
        low = rng.uniform(-1.5, 0.0, (batch, n))
        high = low + rng.uniform(0.2, 2.0, (batch, n))
        high = np.where(rng.random((batch, n)) < 0.1, low, high)
    p = low + (high - low) * rng.uniform(0.05, 0.95, (batch, n))
    G = rng.normal(size=(batch, k, n))
    # Half the rows pass close to p, so that many are active at the projection.
    slack = np.where(rng.random((batch, k)) < 0.5, rng.uniform(MARGIN, 1.0, (batch, k)),
                     rng.uniform(MARGIN, 0.05, (batch, k)))
    h = np.einsum("bkn,bn->bk", G, p) + slack
    a0 = p + rng.normal(size=(batch, n)) * rng.choice([0.3, 1.0, 2.0], size=(batch, 1))
    infeasible = np.zeros(batch, dtype=bool)
    if not degenerate or k < 2:
        return a0, G, h, low, high, infeasible
    for b in range(batch):
        i, j = rng.choice(k, size=2, replace=False)
        kind = rng.integers(0, 5)
        c = rng.uniform(0.1, 10.0)
        if kind == 0:  # duplicate row
            G[b, j], h[b, j] = G[b, i], h[b, i]
        elif kind == 1:  # parallel row, scaled, the same or a looser bound
            G[b, j], h[b, j] = c * G[b, i], c * h[b, i] + rng.choice([0.0, rng.uniform(0.0, 0.1)])
        elif kind == 2:  # anti-parallel row: a slab around p
            G[b, j], h[b, j] = -c * G[b, i], -c * (G[b, i] @ p[b]) + c * rng.uniform(MARGIN, 0.2)
        elif kind == 3:  # zero row, always satisfied
            G[b, j], h[b, j] = 0.0, rng.choice([0.0, rng.uniform(0.0, 1.0)])
        if rng.random() < 0.5:  # rows of very different scales
            scale = 10.0 ** rng.uniform(-2, 2, k)
            G[b], h[b] = G[b] * scale[:, None], h[b] * scale
        if rng.random() < infeasible_share:
            infeasible[b] = True
            i, j = rng.choice(k, size=2, replace=False)
            m = rng.uniform(MARGIN, 0.5)
            if rng.random() < 0.8:  # g a <= g p and -c g a <= -c g p - m: adding them gives 0 <= -m
                g = rng.normal(size=n)
                G[b, i], h[b, i] = g, g @ p[b]
                G[b, j], h[b, j] = -c * g, -c * (g @ p[b]) - m
            else:
                G[b, j], h[b, j] = 0.0, -m
    return a0, G, h, low, high, infeasible


# --------------------------------------------------------------------------- exhaustive reference


def enumerate_reference(a0, G, h, low, high, *, soft: bool, rho: float = RHO, tol: float = 1e-9):
    """The exact projection by trying every classification (see the module doc), in numpy.

    Returns ``(action [B, n], infeasible [B])``; ``action`` is NaN where infeasible.
    Raises if two classifications that pass the KKT check disagree (a bug here).
    """
    batch, k, n = G.shape
    row_states = (0, 1, 2) if soft else (0, 1)  # inactive, active, penalized
    combos = [(rows, coords) for rows in itertools.product(row_states, repeat=k)
              for coords in itertools.product((0, 1, 2), repeat=n)]  # free, at low, at high
    rows = np.array([c[0] for c in combos]).reshape(len(combos), k)
    coords = np.array([c[1] for c in combos]).reshape(len(combos), n)
    # [B, C, ...] for every instance and classification.
    act = (rows == 1)[None].astype(float)
    pen = (rows == 2)[None].astype(float)
    at_lo, at_hi = (coords == 1)[None], (coords == 2)[None]
    free = (~(at_lo | at_hi)).astype(float)
    lo, hi = low[:, None], high[:, None]
    bnd = np.where(at_lo, lo, np.where(at_hi, hi, 0.0))
    Gb = G[:, None]
    a0e = a0[:, None] - rho / 2 * np.einsum("bckn,bck->bcn", np.broadcast_to(Gb, (batch, len(combos), k, n)), np.broadcast_to(pen, (batch, len(combos), k)))
    Ga = Gb * act[..., None] * free[:, :, None, :]
    r = (h[:, None] - np.einsum("bkn,bcn->bck", G, bnd)) * act
    pinv = np.linalg.pinv(Ga)  # [B, C, n, K]
    a0f = a0e * free
    x = a0f + np.einsum("bcnk,bck->bcn", pinv, r - np.einsum("bckn,bcn->bck", Ga, a0f))
    a = x * free + bnd
    nu = np.einsum("bcnk,bcn->bck", pinv, a0f - x)  # Ga^T nu = a0f - x, least squares
    nu = nu + rho / 2 * pen
    viol = np.einsum("bkn,bcn->bck", G, a) - h[:, None]
    norms = np.linalg.norm(G, axis=-1)[:, None]
    norms = np.where(norms > 0, norms, 1.0)
    vn, lam = viol / norms, nu * norms
    beta = a0[:, None] - a - np.einsum("bkn,bck->bcn", G, nu)
    ok = np.all(np.abs(np.einsum("bckn,bcn->bck", Ga, x) - r) <= tol * norms, -1)  # consistent equalities
    ok &= np.all(np.abs(beta * free) <= tol, -1)  # stationarity on free coordinates
    ok &= np.all(np.where(act > 0, lam >= -tol, True), -1)
    if soft:
        ok &= np.all(np.where(act > 0, lam <= rho / 2 * norms + tol, True), -1)
        ok &= np.all(np.where(pen > 0, vn >= -tol, True), -1)
    ok &= np.all(np.where((act + pen) == 0, vn <= tol, True), -1)
    ok &= np.all(np.where(free > 0, (a >= lo - tol) & (a <= hi + tol), True), -1)
    tight = (hi - lo) <= 0
    ok &= np.all(np.where(at_hi, (beta >= -tol) & ~tight, True), -1)
    ok &= np.all(np.where(at_lo, (beta <= tol) | tight, True), -1)
    found = ok.any(1)
    first = ok.argmax(1)
    action = np.where(found[:, None], a[np.arange(batch), first], np.nan)
    spread = np.where(ok[..., None], np.abs(a - action[:, None]), 0.0).max(axis=(1, 2))
    assert np.all(spread[found] <= 1e-7), "two KKT points differ: the reference is wrong"
    return action, ~found
