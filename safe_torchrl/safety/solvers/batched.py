"""Batched projection backend in pure torch (``solver="batched"``): exact, certified, differentiable.

The projection (see :mod:`safe_torchrl.safety.projection`) is a tiny strictly convex QP per
instance, solved for the whole batch at once in float64 with no per-instance Python loop:

1. :mod:`.interior_point`: a Mehrotra predictor-corrector on the normalized problem (unit-norm
   rows), one n x n factor per iteration whatever the number of rows K;
2. :mod:`.active_set`: its iterate read as a classification of rows and coordinates, solved
   exactly as an equality QP, corrected by primal-dual active-set rounds, and checked against
   the KKT conditions;
3. :mod:`.certificate`: a hard instance is called infeasible only with a Farkas proof;
4. :mod:`.implicit_backward`: the last equality solve's implicit derivative is the backward;
5. :mod:`.few_rows`: with few rows, or many structured ones, active-set rounds of small row-space
   solves first (nearly every 3-agent instance, and 95% of give_way's, ends there; the interior
   point gets the rest);
6. :mod:`.cascade`: strings these together, selecting the unfinished instances on the CPU and
   running a fixed schedule without host-device syncs elsewhere;
7. :mod:`.blocks`: on the CPU, a large action whose rows couple few coordinates (a team's pair
   rows) is first split into independent blocks, each solved as an instance of its own.

Every tuning value is a field of :class:`~.options.SolverOptions`.
"""
from __future__ import annotations

import contextlib
import dataclasses
from typing import Iterator

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.blocks import solve_in_blocks
from safe_torchrl.safety.solvers.cascade import solve_float64
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem
from safe_torchrl.safety.solvers.result import Projection, Status

OPTIONS = SolverOptions()  # what solve() uses when given none


@contextlib.contextmanager
def solved_whole() -> Iterator[None]:
    """Inside the block, :func:`solve` never splits a batch into blocks (for side-by-side timings)."""
    global OPTIONS
    kept = OPTIONS
    OPTIONS = dataclasses.replace(kept, blocks_min_n=0)
    try:
        yield
    finally:
        OPTIONS = kept


def solve(action: Tensor, G: Tensor, h: Tensor, *, soft: bool, rho: float, low, high,
          options: SolverOptions | None = None) -> Projection:
    """The projection of ``action`` (see :func:`safe_torchrl.safety.project`; ``rho`` as there, against
    1/2 ||a - action||^2), batched, in float64.

    Returns the caller's dtype, with :attr:`Projection.status`; differentiable in ``action``,
    ``G``, ``h``, ``low``, ``high``. ``infeasible``: proved infeasible (hard only; ``project``
    also flags the ``UNSOLVED`` instances: a soft one is ``APPROXIMATE`` unless its answer is
    not finite).
    """
    opt = OPTIONS if options is None else options
    # Split only where G's gradient is not wanted: a block's rows leave out the zeros that couple
    # it to other blocks, whose derivatives (not zero in general) would be lost.
    if (opt.blocks_min_n and action.shape[1] >= opt.blocks_min_n and action.device.type == "cpu"
            and low is not None and high is not None and not (torch.is_grad_enabled() and G.requires_grad)):
        split = solve_in_blocks(lambda *part: _solve_whole(*part, soft=soft, rho=rho, opt=opt), action, G, h, low,
                                high, soft=soft, max_share=opt.blocks_max_share)
        if split is not None:
            return split
    return _solve_whole(action, G, h, low, high, soft=soft, rho=rho, opt=opt)


def _solve_whole(action: Tensor, G: Tensor, h: Tensor, low, high, *, soft: bool, rho: float,
                 opt: SolverOptions) -> Projection:
    """:func:`solve` without splitting the batch into blocks."""
    prob = Problem.build(action, G, h, low, high, opt.tight_tol)
    safe, slack, status = solve_float64(prob, soft=soft, rho=2.0 * rho, opt=opt)  # the stages' rho: against ||.||^2
    infeasible = status == int(Status.INFEASIBLE)
    return Projection(safe.to(action.dtype), slack.to(action.dtype), infeasible, status)
