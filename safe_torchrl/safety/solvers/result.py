"""What every backend returns and the answer check they share (imported by the backends and by
:mod:`safe_torchrl.safety.projection`, which re-exports it; kept apart so neither imports the other)."""
from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple

import torch
from torch import Tensor

FEASIBILITY_TOL = 1e-7  # in the units of unit-norm rows, relative to 1 + |h_k| / ||G_k||


class Status(IntEnum):
    """Per-instance outcome of a projection, the values of :attr:`Projection.status`."""

    SOLVED = 0  #: the optimum: the returned action passed the optimality (KKT) check, or was safe already
    INFEASIBLE = 1  #: hard only: proved infeasible (a Farkas certificate); the clipped (or least-violation) action
    NOT_FINITE = 2  #: a non-finite input; the clipped action (NaNs read as 0) is returned
    APPROXIMATE = 3  #: optimality not certified, but the returned action meets the rows (soft: with its slack)
    UNSOLVED = 4  #: hard: neither solved nor proved infeasible (the clipped action, which violates some row)


class Projection(NamedTuple):
    """Result of :func:`~safe_torchrl.safety.projection.project`.

    ``action`` [B, n] the safe action; ``slack`` [B, K] (zeros for hard, except least-violation
    answers); ``infeasible`` [B]: the instance got the fallback, not a solution of its QP: hard,
    proved infeasible, unsolved (:func:`~safe_torchrl.safety.projection.project` flags those) or
    a non-finite input; soft, a non-finite input or answer (a soft problem always has a solution:
    one not solved to optimality comes back ``APPROXIMATE``, its rows met with its slack). ``status`` [B] int8 (:class:`Status`) says which case
    each instance is, e.g. for a layer to log instances neither solved nor proved infeasible
    (``Status.UNSOLVED``); None where a backend does not report it.
    """

    action: Tensor
    slack: Tensor
    infeasible: Tensor
    status: Tensor | None = None


def rows_satisfied(G: Tensor, h: Tensor, action: Tensor, slack: Tensor | None = None,
                   tol: float = FEASIBILITY_TOL) -> Tensor:
    """Per instance: ``action`` (finite) meets every row of ``G a <= h (+ slack)`` to the tolerance
    the backends share. Scale-invariant: row k, divided by its norm, may be violated by
    ``tol * (1 + |h_k| / ||G_k||)`` (a zero row by ``tol * (1 + |h_k|)``; the batched backend passes
    ``SolverOptions.row_tol``, default ``FEASIBILITY_TOL``).
    [B] bool."""
    with torch.no_grad():
        G, h, action = G.detach().double(), h.detach().double(), action.detach().double()
        violation = torch.bmm(G, action.unsqueeze(-1)).squeeze(-1) - h
        if slack is not None:
            violation = violation - slack.detach().double()
        norms = torch.linalg.vector_norm(G, dim=-1)
        norms = torch.where(norms > 0, norms, torch.ones_like(norms))
        ok = (violation / norms <= tol * (1 + h.abs() / norms)).all(-1)
        return ok & torch.isfinite(action).all(-1)


def clip_to_box(action: Tensor, low: Tensor | None, high: Tensor | None) -> Tensor:
    """``action`` clipped into the box (a no-op side where the bound is None)."""
    if low is not None:
        action = torch.maximum(action, low)
    if high is not None:
        action = torch.minimum(action, high)
    return action


def better_soft_point(a0: Tensor, G: Tensor, h: Tensor, point: Tensor, slack: Tensor, clip: Tensor,
                      failed: Tensor, rho: float) -> tuple[Tensor, Tensor]:
    """A soft problem always has a solution, and every point of the box meets its rows with the
    slack ``(G a - h)+``: each ``failed`` instance [B] keeps the better, by the soft objective
    ``||a - a0||^2 + rho * sum(slack)`` (the backends' rho, twice the public one), of the solver's
    ``point`` and the clipped action ``clip``, with that slack; the others keep ``point`` and
    ``slack``. Returns ``(action, slack)``; the caller marks the failed ones ``APPROXIMATE``."""

    def violation(a):
        return (torch.bmm(G, a.unsqueeze(-1)).squeeze(-1) - h).clamp(min=0)

    def objective(a, eps):
        return ((a - a0) ** 2).sum(-1) + rho * eps.sum(-1)

    with torch.no_grad():
        own = torch.nan_to_num(point.detach(), nan=float("inf"))
        own_slack, clip_slack = violation(own), violation(clip.detach())
        own_ok = torch.isfinite(own).all(-1) & torch.isfinite(own_slack).all(-1)
        better = own_ok & (torch.nan_to_num(objective(own, own_slack), nan=float("inf"))
                           <= objective(clip.detach(), clip_slack))
    keep = (failed & better).unsqueeze(-1)
    use_clip = (failed & ~better).unsqueeze(-1)
    slack = torch.where(keep, violation(point), torch.where(use_clip, clip_slack, slack))
    return torch.where(use_clip, clip, point), slack
