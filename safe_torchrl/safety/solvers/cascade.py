"""The stages strung together: who gets polished when, what counts as finished, and the final answer.

- **CPU (a cascade).** Reading a flag on the host costs nothing there, so each stage keeps only
  the instances it did not finish for the next: the active-set rounds of :mod:`.few_rows` first,
  with few rows, or with many rows that each couple few coordinates (an agent's or a pair's:
  then solved on the active rows only); nearly every collector instance ends there. Soft ones
  then try the hard interior point's first checkpoint (polished as soft); then the interior
  point, which stops at each checkpoint to polish, check and (hard) try a certificate, and goes on with the
  rest. With many rows it runs in float32 first (half the memory traffic: only the
  classification comes from it; the polish and checks are float64), the unfinished restart
  in float64. Equality solves hold only the active rows (``compact``).
- **Other devices (CUDA).** Selecting instances would be a host-device sync, so every instance
  runs to the last checkpoint and keeps, by mask, the result of the first checkpoint that
  finished it (with few rows, :mod:`.few_rows`' fixed number of rounds first). Nothing in the
  forward syncs, unless ``no_sync_exit_reads`` lets it stop where every instance has finished.

An instance is finished when its polish passes the KKT check (``Status.SOLVED``) or, hard only,
when the interior point's row multipliers prove it infeasible (``Status.INFEASIBLE``, see
:mod:`.certificate`). One that neither does by the last checkpoint keeps that polish's point if
it meets the rows (``Status.APPROXIMATE``), else (hard) the clipped action (``Status.UNSOLVED``):
never flagged infeasible without the proof. A soft instance always has an answer: one not solved
keeps the better of that point and the clip, with the slack that makes its rows hold (``APPROXIMATE``). The answer is always the equality solve of the
classification that finished, through :class:`.ActiveSetProjection` when a gradient is wanted
(CPU: each stage's last solve, merged by index; elsewhere one solve of the merged classifications).
"""
from __future__ import annotations

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.active_set import Polished, State, classify, polish
from safe_torchrl.safety.solvers.few_rows import few_rows_stage
from safe_torchrl.safety.solvers.implicit_backward import ActiveSetProjection
from safe_torchrl.safety.solvers.interior_point import InteriorPoint
from safe_torchrl.safety.solvers.options import SolverOptions
from safe_torchrl.safety.solvers.problem import Problem, mv
from safe_torchrl.safety.solvers.result import Status, better_soft_point, clip_to_box, rows_satisfied

_STATUS = torch.int8


class _Board:
    """The batch's current best per instance: a polish's result and a status (``a`` differentiable
    where the polish's last solve was)."""

    def __init__(self, prob: Problem):
        B, K, n = prob.G.shape
        dev = prob.a0.device
        no = torch.zeros(B, K, dtype=torch.bool, device=dev)
        no_n = torch.zeros(B, n, dtype=torch.bool, device=dev)
        self.a = torch.zeros(B, n, dtype=prob.Gn.dtype, device=dev)
        self.lam = torch.zeros(B, K, dtype=prob.Gn.dtype, device=dev)
        self.st = State(no, no, no_n, no_n)
        self.status = torch.full((B,), int(Status.UNSOLVED), dtype=_STATUS, device=dev)

    def put(self, idx: Tensor | None, p: Polished, certified: Tensor) -> Tensor:
        """Write ``p`` for the instances ``idx`` (None: all); returns the finished ones among them [len(idx)] bool."""
        if idx is None:
            self.a, self.lam, self.st, self.status = p.a, p.lam, p.st, _status(p.ok, certified)
            return p.ok | certified
        self.a = self.a.index_put((idx,), p.a)
        self.lam = self.lam.index_put((idx,), p.lam)
        self.st = self.st.put(idx, p.st)
        self.status = self.status.index_put((idx,), _status(p.ok, certified))
        return p.ok | certified

    def where(self, take: Tensor, p: Polished, certified: Tensor) -> None:
        """Write ``p`` where ``take`` [B] (every instance present: no selection, no sync)."""
        t = take.unsqueeze(-1)
        self.a = torch.where(t, p.a, self.a)
        self.lam = torch.where(t, p.lam, self.lam)
        self.st = p.st.where(take, self.st)
        self.status = torch.where(take, _status(p.ok, certified), self.status)


def _status(ok: Tensor, certified: Tensor) -> Tensor:
    status = torch.where(certified, int(Status.INFEASIBLE), int(Status.UNSOLVED))
    return torch.where(ok, int(Status.SOLVED), status).to(_STATUS)


def _no_certificate(p: Polished) -> Tensor:
    return torch.zeros_like(p.ok)


def _checkpoint(prob, ipm: InteriorPoint, *, soft: bool, rho: float, rounds: int, opt: SolverOptions,
                compact: bool, last_solve, last: bool) -> tuple[Polished, Tensor]:
    """Polish the interior point's current iterate; (hard) with whether it proved the instance
    infeasible. At the ``last`` checkpoint an unsolved instance whose polished point violates the
    rows keeps the interior point's iterate instead where that meets them (``APPROXIMATE``, no
    gradient): on weakly active rows the iterate can be exact while no classification passes."""
    with torch.no_grad():
        a, lam, beta = ipm.point(prob.tight, prob.fixed)
        st = classify(prob, a, lam, beta, rho)
    p = polish(prob, st, lam, rho=rho, rounds=rounds, opt=opt, compact=compact, last_solve=last_solve)
    certified = _no_certificate(p) if soft else ipm.certify() & ~p.ok
    if last:
        with torch.no_grad():
            a_ipm = clip_to_box(a, prob.lo, prob.hi)
            a_pol = clip_to_box(p.a.detach(), prob.lo, prob.hi)
            slack = (lambda x: (mv(prob.G, x) - prob.h).clamp(min=0)) if soft else (lambda x: None)
            use = (~p.ok & ~certified & ~rows_satisfied(prob.G, prob.h, a_pol, slack(a_pol), opt.row_tol)
                   & rows_satisfied(prob.G, prob.h, a_ipm, slack(a_ipm), opt.row_tol))
        p.a = torch.where(use.unsqueeze(-1), a, p.a)
    return p, certified


def _differentiable(rho: float, opt: SolverOptions, compact: bool):
    """A polish's last solve through :class:`ActiveSetProjection` (for ``polish(last_solve=...)``)."""

    def last_solve(prob: Problem, st: State, lam: Tensor):
        return ActiveSetProjection.apply(prob.a0, prob.G, prob.h, prob.lo, prob.hi, prob, st, lam, rho, opt, compact)

    return last_solve


def _sparse(prob: Problem, opt: SolverOptions) -> bool:
    """Whether the rows couple, on average, at most ``opt.many_rows_coupling`` of the action's
    coordinates (a host read: CPU only). A multi-agent task's rows do: an agent's static rows
    touch its own action, a pair's rows the two agents'."""
    coupled = (prob.Gn != 0).sum(-1).float().mean()
    return float(coupled) <= opt.many_rows_coupling * prob.G.shape[2]


def _cascade(prob: Problem, board: _Board, *, soft: bool, rho: float, opt: SolverOptions, grad: bool) -> None:
    """Each polish's last solve is the differentiable one where ``grad``: ``board.a`` is the answer."""
    B, K, n = prob.G.shape
    idx = torch.arange(B, device=prob.a0.device)  # the global indices of the unfinished instances
    many = K > opt.few_rows
    compact = many  # gathering the active rows pays off only with many rows
    last_solve = _differentiable(rho, opt, compact) if grad else None
    # With many rows the rounds run where few rows are active at once (a task's obstacle and octagon
    # rows), each solve holding only the active rows; what they leave (or give up on) goes on.
    if not many or (opt.many_rows_rounds and _sparse(prob, opt)):
        p = few_rows_stage(prob, rho=rho, opt=opt, sync=True, grad=grad, many=many)
        done = board.put(None, p, _no_certificate(p))
        if bool(done.all()):
            return
        keep = (~done).nonzero().squeeze(1)
        idx, prob = idx[keep], prob.pick(keep)
    schedule = (opt.checkpoints_many_rows if many else opt.checkpoints_few_rows)
    f32 = opt.float32_checkpoints_many_rows if many else ((), ())
    stages = []  # (soft interior point, dtype, checkpoints); each starts from scratch on the unfinished
    if soft and opt.soft_tries_hard_first:
        # A hard-feasible soft problem whose multipliers stay under the cap has the hard solution;
        # the hard interior point gets there in fewer, cheaper iterations. Polished as soft.
        stages.append((False, torch.float32 if f32[0] else torch.float64, (f32[0] or schedule[0])[:1]))
    if f32[int(soft)]:
        stages.append((soft, torch.float32, f32[int(soft)]))
    stages.append((soft, torch.float64, schedule[int(soft)]))
    for number, (ipm_soft, dtype, checkpoints) in enumerate(stages):
        final = number == len(stages) - 1
        ipm = InteriorPoint(prob, soft=ipm_soft, rho=rho, options=opt, dtype=dtype)
        iters = 0
        for j, checkpoint in enumerate(checkpoints):
            last = final and j == len(checkpoints) - 1
            inverse = ipm_soft and checkpoint <= opt.fast_ipm_iters and n <= opt.small_n
            ipm.run(checkpoint - iters, inverse=inverse)
            iters = checkpoint
            p, certified = _checkpoint(prob, ipm, soft=soft, rho=rho, opt=opt, compact=compact,
                                       last_solve=last_solve, last=last,
                                       rounds=opt.final_pdas_rounds if last else opt.checkpoint_pdas_rounds)
            done = board.put(idx, p, certified)
            if last or bool(done.all()):
                return
            keep = (~done).nonzero().squeeze(1)
            ipm.keep(keep)
            idx, prob = idx[keep], prob.pick(keep)


def _no_sync(prob: Problem, board: _Board, *, soft: bool, rho: float, opt: SolverOptions) -> None:
    checkpoints = opt.checkpoints_no_sync[int(soft)]
    finished = torch.zeros_like(board.status, dtype=torch.bool)
    if prob.G.shape[1] <= opt.few_rows:
        p = few_rows_stage(prob, rho=rho, opt=opt, sync=False, grad=False)
        board.where(p.ok, p, _no_certificate(p))
        finished = p.ok
        if opt.no_sync_exit_reads and bool(finished.all()):
            return
    ipm = InteriorPoint(prob, soft=soft, rho=rho, options=opt)
    iters = 0
    for number, checkpoint in enumerate(checkpoints):
        last = number == len(checkpoints) - 1
        ipm.run(checkpoint - iters)
        iters = checkpoint
        p, certified = _checkpoint(prob, ipm, soft=soft, rho=rho, opt=opt, compact=False, last_solve=None, last=last,
                                   rounds=opt.final_pdas_rounds if last else opt.checkpoint_pdas_rounds)
        now = p.ok | certified
        board.where(~finished & (now | last), p, certified)
        finished = finished | now
        if opt.no_sync_exit_reads and not last and bool(finished.all()):
            return


def solve_float64(prob: Problem, *, soft: bool, rho: float, opt: SolverOptions) -> tuple[Tensor, Tensor, Tensor]:
    """``(action, slack, status)`` for ``prob`` (float64, differentiable in the caller's tensors)."""
    B, K, n = prob.G.shape
    lo, hi = prob.lo, prob.hi
    if K == 0:  # no rows: the projection is the clip to the box
        status = torch.full((B,), int(Status.SOLVED), dtype=_STATUS, device=prob.a0.device)
        return clip_to_box(prob.a0, lo, hi), prob.h, status
    rho_eff = rho if soft else 0.0
    board = _Board(prob)
    select = prob.a0.device.type in opt.cascade_devices
    grad = torch.is_grad_enabled() and any(x is not None and x.requires_grad for x in (prob.a0, prob.G, prob.h, lo, hi))
    if select:
        _cascade(prob, board, soft=soft, rho=rho_eff, opt=opt, grad=grad)
        a = board.a
    else:  # one differentiable solve of the merged classifications: one autograd node, not one per checkpoint
        _no_sync(prob, board, soft=soft, rho=rho_eff, opt=opt)
        a = _with_gradient(board, _differentiable(rho_eff, opt, False)(prob, board.st, board.lam)[0]) if grad \
            else board.a
    safe = clip_to_box(a, lo, hi)
    if soft:
        slack = torch.where(board.st.penalized, (mv(prob.G, safe) - prob.h).clamp(min=0), 0.0)
        rows_ok = rows_satisfied(prob.G, prob.h, safe, slack, opt.row_tol)
    else:
        slack = torch.zeros_like(prob.h)
        rows_ok = rows_satisfied(prob.G, prob.h, safe, tol=opt.row_tol)
    status = board.status
    if select and bool((rows_ok & (status == int(Status.SOLVED))).all()):  # the usual case (a free read on the CPU)
        return safe, slack, status
    fallback = clip_to_box(prob.a0, lo, hi)
    unfinished = status == int(Status.UNSOLVED)
    status = torch.where(unfinished & rows_ok, int(Status.APPROXIMATE), status)
    status = torch.where((status == int(Status.SOLVED)) & ~rows_ok, int(Status.UNSOLVED), status).to(_STATUS)
    if soft:
        return _best_soft_point(prob, safe, slack, status, fallback, rho)
    use_fallback = (status == int(Status.UNSOLVED)) | (status == int(Status.INFEASIBLE))
    safe = torch.where(use_fallback.unsqueeze(-1), fallback, safe)
    return safe, slack, status


REPRODUCES_TOL = 1e-9  # two equality solves of one classification agree to rounding (float64)


def _with_gradient(board: _Board, a_solve: Tensor) -> Tensor:
    """``board.a`` exactly (the answer without autograd), with the gradient of ``a_solve``, the
    re-solve of each instance's classification, where that reproduces the answer: an instance that
    kept the interior point's iterate at the last checkpoint (or whose classification failed)
    keeps its point, without a gradient, as on the cascade."""
    same = ((a_solve.detach() - board.a).abs() <= REPRODUCES_TOL * (1 + board.a.abs())).all(-1, keepdim=True)
    return board.a + torch.where(same, a_solve - a_solve.detach(), torch.zeros_like(a_solve))


def _best_soft_point(prob: Problem, safe: Tensor, slack: Tensor, status: Tensor, fallback: Tensor,
                     rho: float) -> tuple[Tensor, Tensor, Tensor]:
    """An unsolved soft instance keeps the better of the solver's point and the clipped action
    (:func:`~.result.better_soft_point`), as ``APPROXIMATE`` where that answer is finite (never the
    raw action by default)."""
    unsolved = status == int(Status.UNSOLVED)
    safe, slack = better_soft_point(prob.a0, prob.G, prob.h, safe, slack, fallback, unsolved, rho)
    finite = torch.isfinite(safe).all(-1) & torch.isfinite(slack).all(-1)
    status = torch.where(unsolved & finite, int(Status.APPROXIMATE), status).to(_STATUS)
    return safe, slack, status
