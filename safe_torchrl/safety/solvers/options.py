"""Every tuning value of the batched backend, in one place (:class:`SolverOptions`)."""
from __future__ import annotations

from dataclasses import dataclass

from safe_torchrl.safety.solvers.result import FEASIBILITY_TOL


@dataclass(frozen=True)
class SolverOptions:
    """Tuning of the batched backend. The defaults are what ``solver="batched"`` uses; a test or a
    benchmark may pass another instance to :func:`safe_torchrl.safety.solvers.batched.solve`.
    Iteration counts were set on the benchmark's problems (3 agents: n=6, K=6; 10 agents: n=20,
    K=90) and on tight random ones (Gaussian rows, gaps 1e-3..1e-9): see ``tests/test_solver_tight.py``."""

    cascade_devices: tuple[str, ...] = ("cpu",)
    """Devices where the stages keep only the unfinished instances for the next one (reading a flag
    on the host is free there). Elsewhere (CUDA) that selection would be a host-device sync, so
    every instance runs every stage and results are merged by mask (``()`` forces that path)."""

    blocks_min_n: int = 128
    """CPU, with a box: an action of at least this many coordinates (64 agents of 2) is split into
    independent blocks first (:mod:`.blocks`: rows the box cannot violate dropped, the rest's
    connected components solved apart), where that pays (``blocks_max_share``); 0 turns it off.
    What the split saves is the dense factors of a large action; below this the few-row rounds
    already end nearly every instance and the split's ~50 ops only add (measured side by side:
    no gain at 8 to 32 agents in one env, nor at 20 agents x 100 envs in the collector; 1.3x at
    64 agents, 3.4x at 128, 10x at 256, 43x at 512; docs/BENCHMARKS.md)."""

    blocks_max_share: float = 0.5
    """The blocks are solved only where their padded size, blocks x n_b^3 (a factor's cost), is at
    most this share of the batch's, B x n^3 (else the batch is solved whole)."""

    few_rows: int = 12
    """Up to this many rows the active-set rounds of :mod:`.few_rows` run first (each a K x K
    factor, cheap only while K is small), and the interior point gets the ``*_few_rows``
    checkpoints for what they leave."""

    few_rows_rounds: int = 6
    """Few rows only: primal-dual active-set rounds of :mod:`.few_rows` from the clipped action's
    classification (on the CPU it stops earlier, as soon as no classification changes)."""

    many_rows_rounds: bool = True
    """CPU, above ``few_rows`` rows: the few-row rounds run first here too, each solve holding only the
    active rows (a task's obstacle and octagon rows are many, its active ones few), with the two
    safeguards of ``stuck_row_tol`` and ``many_rows_give_up_after``; False: straight to the
    interior point."""

    many_rows_coupling: float = 0.75
    """Many rows: the rounds run where the rows couple, on average, at most this share of the
    action's coordinates (a task's rows touch an agent's or a pair's coordinates: give_way 0.56,
    passage 0.27); dense rows (the bench's synthetic families: every coordinate) have many
    near-active rows at once, on which the rounds cycle, and go straight to the interior point."""

    many_rows_give_up_after: int = 2
    """Many rows: after this many rounds with more than half of the instances still changing their
    classification, the rounds stop and those go on to the interior point (generic rows, many of
    them near-active, cycle)."""

    stuck_row_tol: float = 0.1
    """Many rows' rounds, at the clip's classification: an active row whose unit-norm part on the
    free coordinates is at most this frees the coordinates it weighs more than this from their
    bounds (:func:`.few_rows._release`; give_way's random exploration actions cycled in the box's
    corners without it); 0 turns it off."""

    few_rows_narrow: int = 64
    """CPU: once at most half of more than this many instances still change their classification, the
    next rounds solve only those (below it, selecting costs more ops than the smaller solves save)."""

    checkpoints_few_rows: tuple[tuple[int, ...], tuple[int, ...]] = ((5, 8, 12, 16, 24, 32, 48, 64),
                                                                     (5, 10, 16, 24, 32, 48, 64))
    """(hard, soft) interior-point iteration counts at which the cascade polishes and checks; the
    instances neither solved nor proved infeasible go on. ~99.7% of 3-agent instances end at 5."""

    checkpoints_many_rows: tuple[tuple[int, ...], tuple[int, ...]] = ((10, 13, 16, 20, 28, 40, 64),
                                                                      (12, 16, 20, 28, 40, 64))
    """As ``checkpoints_few_rows`` above ``few_rows`` rows. At K = 90: none passes before ~8
    iterations; the benchmark's problems end by 10-12, tight ones (gaps 1e-3) by 16-20; a few
    degenerate ones need more, hence the long tail (each stop costs one polish of the rest)."""

    float32_checkpoints_many_rows: tuple[tuple[int, ...], tuple[int, ...]] = ((10, 12), ())
    """CPU, above ``few_rows`` rows: (hard, soft) checkpoints of a first interior point in float32
    (~1.5x faster per iteration); the instances it leaves unfinished restart on the float64
    schedule. Its classification is as good as float64's up to ~12 iterations at K = 90, not later
    (float32 resolution). Correctness never depends on it: polish and checks are float64. None for
    the soft interior point: the soft instances left by the hard-first stage are mostly the ones a
    float32 soft run cannot classify either (tight family: 635 of 640 went on), so it only cost time;
    the hard-first stage (``soft_tries_hard_first``) still runs in float32."""

    checkpoints_no_sync: tuple[tuple[int, ...], tuple[int, ...]] = ((12, 24, 40, 64), (24, 40, 64))
    """(hard, soft) checkpoints off ``cascade_devices``: every instance runs to the last, and each
    keeps the result of the first checkpoint that solved it or proved it infeasible."""

    no_sync_exit_reads: bool = False
    """Off ``cascade_devices``: read on the host, after the few-row stage and at each checkpoint but
    the last, whether every instance has finished, and stop there if so (at most
    ``len(checkpoints)`` syncs a call; the answer is the same bit for bit). On recorded calls with
    this path forced on the CPU it saved 11-20% at 3 agents and nothing on give_way or passage,
    where some instance of nearly every call runs the whole schedule (docs/BENCHMARKS.md "The
    no-sync path's early exit"), so the default keeps the step free of host syncs until
    ``python -m safe_torchrl.bench.gpu`` has timed it on a GPU."""

    soft_tries_hard_first: bool = True
    """CPU: a soft instance is first polished (as soft) from the hard interior point at its first
    checkpoint (in float32 with many rows, see ``float32_checkpoints_many_rows``). Where the hard
    problem is feasible and its multipliers stay under rho/2 (the collector's usual case) that is
    the soft solution, reached in fewer and cheaper iterations than the soft interior point's;
    the others start the soft one from scratch."""

    checkpoint_pdas_rounds: int = 1
    """Active-set rounds of the polish at a checkpoint before the last."""

    final_pdas_rounds: int = 3
    """Active-set rounds of the polish at the last checkpoint."""

    fast_ipm_iters: int = 5
    """Soft only: up to this iteration, small systems (n <= ``small_n``) are solved by explicit
    inverses (faster at large batches; later iterations are ill-conditioned and use Cholesky
    factors; hard problems never do, see :class:`.InteriorPoint`)."""

    small_n: int = 8
    """Action size up to which explicit batched inverses beat Cholesky solves."""

    ipm_step_to_boundary: float = 0.99
    """Fraction of the largest step keeping slacks and multipliers positive."""

    ipm_mu_min: float = 1e-15
    """An instance whose mean complementarity is below this stops moving (no NaN from a vanishing slack)."""

    ipm_start_inset: float = 0.1
    """The interior point starts inside the box: the action clipped to this share of the box's
    width from each bound (with one bound: this distance from it)."""

    ipm_soft_box_s0: float = 1.0
    """Soft problems: the box slacks' start (the rows' start is primal-feasible, see the code)."""

    ipm_s0_min: float = 1.0
    """Hard start: a slack below this starts here, the difference carried as primal residual."""

    ipm_soft_eps0: float = 0.1
    """Soft start: each row's eps starts at its violation's positive part plus this."""

    refine_steps: int = 3
    """Iterative-refinement steps of each equality solve (and of the backward's adjoint solve)."""

    reg: float = 1e-7
    """Regularization of the equality solve's KKT system; refinement removes its bias, and it keeps
    dependent active rows (duplicates, parallel rows) solvable."""

    kkt_tol: float = 1e-9
    """Tolerance of the optimality check, in the units of unit-norm rows."""

    tight_tol: float = 1e-12
    """A coordinate with ``high - low <= tight_tol`` is fixed at ``low``."""

    few_rows_ridge: float = 1e-10
    """Relative ridge of the few-row stage's K x K row-space factor (one refinement step follows),
    so exactly duplicated active rows still factor."""

    row_tol: float = FEASIBILITY_TOL
    """The row check of every answer (:func:`~.result.rows_satisfied`): row k, divided by its norm,
    may be violated by ``row_tol * (1 + |h_k| / ||G_k||)``."""

    certificate_tol: float = FEASIBILITY_TOL
    """An instance is proved infeasible when, for some y >= 0, min over the box of
    y^T (G_n a - h_n) exceeds ``certificate_tol * sum_k y_k (1 + |h_n,k|)`` (unit-norm rows):
    then no point of the box meets the rows within the shared row check's tolerance either."""

    certificate_rounding: float = 1e-13
    """Relative float64 rounding allowance of the certificate's sums (a few hundred terms)."""
