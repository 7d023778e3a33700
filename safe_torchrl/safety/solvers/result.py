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
    answers); ``infeasible`` [B]: hard, proved infeasible or a non-finite input; soft, a
    non-finite input or answer (a soft problem always has a solution: one not solved to
    optimality comes back ``APPROXIMATE``, its rows met with its slack). ``status`` [B] int8 (:class:`Status`) says which case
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
