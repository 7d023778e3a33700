"""The safety projection: one functional entry point, batched, backend-selectable.

Given proposed actions ``action`` [B, n] and linearized constraints ``G a <= h``
(``G`` [B, K, n], ``h`` [B, K]), ``project`` returns the closest action in the
safe set (the paper's Eq. (3), "hard") or the closest action under an exact L1
penalty on the constraint violation (the paper's Eq. (4), "soft"):

- hard: argmin_a 1/2 ||a - action||^2            s.t. G a <= h,       low <= a <= high
- soft: argmin_{a, eps} 1/2 ||a - action||^2 + rho * sum(eps)
                                                 s.t. G a <= h + eps, eps >= 0,
                                                      low <= a <= high

``rho`` has the usual QP meaning (1/2 x'Px + q'x, as qpsolvers, OSQP and the authors' code
write it): rho = 1000 here is 2000 in the paper's printed form ||a - action||^2 + rho ||eps||_1.
The soft problem is always feasible; it equals the hard one whenever the hard one
is feasible and ``rho`` exceeds the largest Lagrange multiplier (exact penalty).
A hard instance that is infeasible is flagged in ``infeasible`` and returns, by
``on_infeasible``, its unprojected action clipped to the box (``"raw"``, the paper's
fallback) or the action of least total row violation (``"least_violation"``: the soft
problem with ``LEAST_VIOLATION_RHO``, its slack reported). A non-finite input is flagged
too and returns its clipped action (NaNs read as 0).
The call never raises for a bad instance. Every backend checks its answer
(:func:`rows_satisfied`): a result that violates its rows or is not finite is never
returned as solved. :attr:`Projection.status` (:class:`Status`) tells the cases apart;
a hard instance is ``Status.INFEASIBLE`` only with a proof of infeasibility, and one a backend
could neither solve nor prove infeasible is ``Status.UNSOLVED``; both get the fallback and are
flagged in ``infeasible``, which thus means "the QP's answer was not executed". On the CPU an instance whose clipped action already satisfies every
row strictly is returned as that clip, without reaching the backend.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from safe_torchrl.safety.solvers import SOLVER_NAMES, get_solver
from safe_torchrl.safety.solvers.result import FEASIBILITY_TOL, Projection, Status, clip_to_box, rows_satisfied

__all__ = ["FEASIBILITY_TOL", "LEAST_VIOLATION_RHO", "ON_INFEASIBLE", "Projection", "Status", "clip_to_box",
           "project", "rows_satisfied"]

ON_INFEASIBLE = ("raw", "least_violation")
# The penalty of the least-violation fallback: large against any multiplier of a well-posed
# row (|g| ~ 0.01-1), so each unit of violation costs more than any move the box allows.
LEAST_VIOLATION_RHO = 1e6


def _as_bound(bound, name: str, batch: int, n: int, like: Tensor) -> Tensor | None:
    if bound is None:
        return None
    if isinstance(bound, (int, float)):  # the layers' case: checked here, no tensor ops
        if not math.isfinite(bound):
            raise ValueError(f"project: `{name}` has a non-finite value ({bound}); give finite bounds, "
                             f"or {name}=None for no bound on that side.")
        return like.new_full((1, 1), float(bound)).expand(batch, n)  # a fill on the device, no host copy
    if not torch.is_tensor(bound) or bound.device.type == "cpu":  # on CUDA this check would be a sync
        values = torch.as_tensor(bound, dtype=torch.float64)
        bad = values.flatten()[~torch.isfinite(values.flatten())]
        if bad.numel():
            raise ValueError(f"project: `{name}` has a non-finite value ({bad[0].item()}); give finite bounds, "
                             f"or {name}=None for no bound on that side.")
    bound = torch.as_tensor(bound, dtype=like.dtype, device=like.device)
    if bound.ndim == 0:
        bound = bound.expand(n)
    if bound.shape not in ((n,), (batch, n)):
        raise ValueError(
            f"project: `{name}` has shape {tuple(bound.shape)}; expected ({n},) or ({batch}, {n}) "
            "to match `action` [B, n], or a scalar, or None for unbounded."
        )
    return bound.expand(batch, n)


def project(
    action: Tensor,
    G: Tensor,
    h: Tensor,
    *,
    soft: bool,
    rho: float = 500.0,
    low=None,
    high=None,
    solver: str = "batched",
    on_infeasible: str = "raw",
) -> Projection:
    """Project ``action`` onto the linearized safe set ``G a <= h`` (see module doc).

    Args:
        action: proposed actions [B, n]. ``action``, ``G`` and ``h`` may mix float32 and
            float64: all three are promoted to the wider dtype, which the result has.
        G: constraint rows [B, K, n].
        h: constraint bounds [B, K].
        soft: solve the slack-penalized problem instead of the hard one.
        rho: L1 penalty weight of the soft problem (> 0), against 1/2 ||a - action||^2;
            ignored when hard.
        low, high: action box, shape [n], [B, n] or scalar, finite; None = unbounded.
        solver: backend name, one of ``SOLVER_NAMES`` (default ``"batched"``).
        on_infeasible: hard only: what an instance not solved (proved infeasible, or
            ``Status.UNSOLVED``) returns, ``"raw"`` (its clipped action) or
            ``"least_violation"`` (see the module doc); its status and flag stay.

    Returns:
        :class:`Projection` ``(action, slack, infeasible, status)``, differentiable with
        respect to ``action``, ``G`` and ``h``. The answer is computed and checked in float64
        and returned in the inputs' dtype: in float32, an action beyond ~1e6 in size can miss
        the row tolerance by its rounding alone (pass float64 for such inputs).

    Example:
        >>> a = torch.tensor([[1.0, 0.0]])
        >>> G = torch.tensor([[[1.0, 0.0]]]); h = torch.tensor([[0.5]])
        >>> project(a, G, h, soft=False).action
        tensor([[0.5000, 0.0000]])
    """
    if solver not in SOLVER_NAMES:
        raise ValueError(f"project: unknown solver {solver!r}; choose one of {sorted(SOLVER_NAMES)}.")
    if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not (rho > 0 and math.isfinite(rho)):
        raise ValueError(f"project: rho={rho!r}; the soft problem's L1 penalty weight must be a finite "
                         "number > 0.")
    if on_infeasible not in ON_INFEASIBLE:
        raise ValueError(f"project: on_infeasible={on_infeasible!r}; choose one of {ON_INFEASIBLE}.")
    for name, x in (("action", action), ("G", G), ("h", h)):
        if torch.is_tensor(x) and x.device.type == "meta":
            raise ValueError(f"project: `{name}` is a meta tensor (shape only, no values); give real tensors.")
    result = _project(action, G, h, soft=soft, rho=float(rho), low=low, high=high, solver=solver)
    # An unsolved instance executes the fallback too: flagged like a proved infeasible one.
    result = result._replace(infeasible=result.infeasible | (result.status == int(Status.UNSOLVED)))
    if not soft and on_infeasible == "least_violation":
        result = _least_violation(result, action, G, h, low=low, high=high, solver=solver)
    return _finite_in_dtype(result, low, high)


def _finite_in_dtype(result: Projection, low, high) -> Projection:
    """A float64 answer that overflows the caller's narrower dtype (|a| or a slack near 3e38 in
    float32) is flagged ``NOT_FINITE`` with the clipped action and no slack, not passed off as
    solved (CPU only: elsewhere the check would be a sync)."""
    action = result.action
    if action.dtype == torch.float64 or action.device.type != "cpu" or action.numel() == 0:
        return result
    finite = torch.isfinite(action).all(1) & torch.isfinite(result.slack).all(1)
    if bool(finite.all()):
        return result
    batch, n = action.shape
    box = clip_to_box(torch.nan_to_num(action, nan=0.0), _as_bound(low, "low", batch, n, action),
                      _as_bound(high, "high", batch, n, action))
    keep = finite.unsqueeze(-1)
    return Projection(torch.where(keep, action, box), torch.where(keep, result.slack, 0.0), result.infeasible | ~finite,
                      torch.where(finite, result.status, int(Status.NOT_FINITE)).to(result.status.dtype))


def _project(action, G, h, *, soft, rho, low, high, solver) -> Projection:
    """:func:`project`'s checks and masking around the backend (no fallback, no dtype check)."""
    action, G, h = _common_dtype(action, G, h)
    if action.ndim != 2:
        raise ValueError(f"project: `action` must be [B, n], got shape {tuple(action.shape)}.")
    batch, n = action.shape
    if n == 0:
        raise ValueError("project: `action` has shape [B, 0]: there is no action to project; give at least "
                         "one action dimension.")
    if G.ndim != 3 or G.shape[0] != batch or G.shape[2] != n:
        raise ValueError(f"project: `G` must be [B={batch}, K, n={n}], got shape {tuple(G.shape)}.")
    k = G.shape[1]
    if h.shape != (batch, k):
        raise ValueError(f"project: `h` must be [B={batch}, K={k}], got shape {tuple(h.shape)}.")
    if isinstance(low, (int, float)) and isinstance(high, (int, float)) and low > high:
        raise ValueError(f"project: the box is empty: low={low} > high={high}; check `low` and `high`.")
    scalar_box = isinstance(low, (int, float, type(None))) and isinstance(high, (int, float, type(None)))
    low = _as_bound(low, "low", batch, n, action)
    high = _as_bound(high, "high", batch, n, action)
    # The empty-box check reads the bounds on the host, so it runs only for CPU bounds: on
    # CUDA it would be a host-device synchronisation on every call (there an empty box is
    # not detected; the backends return some point of the box's clip).
    if (not scalar_box and low is not None and high is not None and low.device.type == "cpu"
            and bool((low > high).any())):
        b, i = (low > high).nonzero()[0].tolist()
        raise ValueError(f"project: the box is empty: low={low[b, i].item()} > high={high[b, i].item()} "
                         f"(instance {b}, dimension {i}); check `low` and `high`.")
    if batch == 0:
        return Projection(action.clone(), action.new_zeros(0, k), torch.zeros(0, dtype=torch.bool, device=action.device),
                          torch.zeros(0, dtype=torch.int8, device=action.device))
    # Non-finite instances are solved as harmless stand-ins, then flagged and given the
    # clipped action (NaNs read as 0): a NaN never reaches a solver or the env.
    finite = torch.isfinite(action).all(1) & torch.isfinite(G).all(2).all(1) & torch.isfinite(h).all(1)
    if action.device.type == "cpu" and bool(finite.all()):  # the usual case: nothing to mask (a free check here)
        return _solve_unsafe_only(_reporting(get_solver(solver)), action, G, h, soft=soft, rho=rho,
                                  low=low, high=high)
    safe_action = torch.where(finite[:, None], action, torch.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0))
    G = torch.where(finite[:, None, None], G, torch.zeros_like(G))
    h = torch.where(finite[:, None], h, torch.ones_like(h))
    result = _solve_unsafe_only(_reporting(get_solver(solver)), safe_action, G, h, soft=soft, rho=rho,
                                low=low, high=high)
    return Projection(
        torch.where(finite[:, None], result.action, clip_to_box(safe_action, low, high)),
        torch.where(finite[:, None], result.slack, torch.zeros_like(result.slack)),
        result.infeasible | ~finite,
        torch.where(finite, result.status, torch.full_like(result.status, int(Status.NOT_FINITE))),
    )


def _least_violation(result: Projection, action, G, h, *, low, high, solver) -> Projection:
    """``result`` (hard) with each instance it did not solve (infeasible or unsolved, finite input)
    given the least-violation action and its slack; status and flag unchanged. On the CPU only
    those instances are re-solved; elsewhere every instance is (no host sync) and kept by mask."""
    failed = (result.status == int(Status.INFEASIBLE)) | (result.status == int(Status.UNSOLVED))
    on_cpu = result.action.device.type == "cpu"
    if on_cpu and not bool(failed.any()):
        return result
    action, G, h = _common_dtype(action, G, h)
    idx = failed.nonzero().squeeze(1) if on_cpu else None
    pick = (lambda x: x[idx]) if on_cpu else (lambda x: x)

    def pick_bound(bound):
        if bound is None or isinstance(bound, (int, float)):
            return bound
        bound = torch.as_tensor(bound)
        return pick(bound) if bound.ndim == 2 else bound

    soft = _project(pick(action), pick(G), pick(h), soft=True, rho=LEAST_VIOLATION_RHO,
                    low=pick_bound(low), high=pick_bound(high), solver=solver)
    if on_cpu:
        return result._replace(action=result.action.index_put((idx,), soft.action),
                               slack=result.slack.index_put((idx,), soft.slack))
    take = failed.unsqueeze(-1)
    return result._replace(action=torch.where(take, soft.action, result.action),
                           slack=torch.where(take, soft.slack, result.slack))


def _reporting(solve):
    """``solve`` with :attr:`Projection.status` filled in where the backend leaves it None (from
    ``infeasible``: hard, ``INFEASIBLE``; soft, ``UNSOLVED``)."""

    def solve_with_status(action, G, h, *, soft, **kwargs) -> Projection:
        out = solve(action, G, h, soft=soft, **kwargs)
        if out.status is not None:
            return out
        flagged = int(Status.UNSOLVED if soft else Status.INFEASIBLE)
        status = torch.where(out.infeasible, flagged, int(Status.SOLVED)).to(torch.int8)
        return out._replace(status=status)

    return solve_with_status


def _common_dtype(action: Tensor, G: Tensor, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``action``, ``G`` and ``h`` in their promoted floating dtype (float32 with float64 -> float64)."""
    for name, x in (("action", action), ("G", G), ("h", h)):
        if not torch.is_tensor(x):
            raise TypeError(f"project: `{name}` must be a torch.Tensor, got {type(x).__name__}.")
        if not x.is_floating_point():
            raise TypeError(f"project: `{name}` has dtype {x.dtype}; give a floating-point tensor "
                            "(float32 or float64).")
    dtype = torch.promote_types(torch.promote_types(action.dtype, G.dtype), h.dtype)
    return action.to(dtype), G.to(dtype), h.to(dtype)


def _solve_unsafe_only(solve, action, G, h, *, soft, rho, low, high) -> Projection:
    """``solve`` for the instances whose clipped action violates some row; the others are exact already.

    An action whose clip to the box satisfies every row strictly is its own projection
    (hard and soft, no slack), with the clip's derivative. On the CPU the backend then sees
    only the other instances (in a collector most actions are safe); elsewhere the split
    would be a host-device sync, so every instance goes to the backend.
    """
    if action.device.type != "cpu":
        return solve(action, G, h, soft=soft, rho=rho, low=low, high=high)
    safe = clip_to_box(action, low, high)
    with torch.no_grad():
        unsafe = ~(torch.bmm(G.detach(), safe.detach().unsqueeze(-1)).squeeze(-1) < h.detach()).all(1)
    if bool(unsafe.all()):
        return solve(action, G, h, soft=soft, rho=rho, low=low, high=high)
    batch, k = h.shape
    slack = action.new_zeros(batch, k)
    infeasible = torch.zeros(batch, dtype=torch.bool)
    status = torch.full((batch,), int(Status.SOLVED), dtype=torch.int8)
    if not bool(unsafe.any()):
        return Projection(safe, slack, infeasible, status)
    idx = unsafe.nonzero().squeeze(1)
    part = solve(action[idx], G[idx], h[idx], soft=soft, rho=rho,
                 low=low[idx] if low is not None else None, high=high[idx] if high is not None else None)
    return Projection(safe.index_put((idx,), part.action), slack.index_put((idx,), part.slack),
                      infeasible.index_put((idx,), part.infeasible), status.index_put((idx,), part.status))

