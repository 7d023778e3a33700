"""Before/after timing of the batched backend: ``python -m safe_torchrl.bench.solver_before_after [--write]``.

Times the old single-module solver (a copy of it, ``--before``, default ``/work/batched_before.py``:
``git show 24a761c:safe_torchrl/safety/solvers/batched.py > /work/batched_before.py``; imported as a module) against the current package, in one process, on the same problems, through
the same front end as :func:`safe_torchrl.safety.project` (the already-safe instances skip the
backend). Per-instance microseconds, forward and forward+backward (grad for the action and
``G``), hard and soft, at 3 agents (n=6, K=6) and 10 agents (n=20, K=90), batch 1024 and 100.
Batch 100 is a collector's case: 80 of the actions are already safe (inside every row), so only
20 reach the solver. Then the bench's ``tight_problems`` at 10 agents, batch 1024. Also reports,
per row, the instances each solver flagged infeasible (hard; every problem here is feasible, so
each flag is false) or unsolved (soft). ``--write`` replaces the section in docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import time

import torch

from safe_torchrl.bench.projection import _time, realistic_problems, tight_problems, write_section
from safe_torchrl.safety.projection import _reporting, _solve_unsafe_only
from safe_torchrl.safety.solvers import batched

TITLE = "Solver refactor: before/after"


def _load_before(path: str):
    spec = importlib.util.spec_from_file_location("batched_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def collector_problems(batch: int, n: int, k: int, safe_share: float = 0.8, seed: int = 1):
    """``realistic_problems`` where a ``safe_share`` of the actions are moved inside every row
    (to the feasible point the generator builds on, so no solve is needed there)."""
    action, G, h = realistic_problems(batch, n, k, seed)
    gen = torch.Generator().manual_seed(seed)
    p = torch.rand(batch, n, generator=gen, dtype=torch.float64) * 1.6 - 0.8
    G2 = 0.0075 * torch.randn(batch, k, n, generator=gen, dtype=torch.float64)
    h2 = torch.einsum("bkn,bn->bk", G2, p) + 0.02 + 0.02 * torch.rand(batch, k, generator=gen, dtype=torch.float64)
    safe = torch.arange(batch) < int(safe_share * batch)
    return (torch.where(safe[:, None], p, action), torch.where(safe[:, None, None], G2, G),
            torch.where(safe[:, None], h2, h))


def _cpu_time(fn, reps: int) -> float:
    """Least process CPU time of ``reps`` calls after a warm-up, seconds: on a shared machine the
    wall time of a one-thread run mostly measures the neighbours."""
    return _time(fn, reps, clock=time.process_time)


def measure(solve, action, G, h, soft: bool, reps: int):
    """(fwd us, fwd+bwd us, flagged) per instance of ``solve`` behind project()'s front end."""
    batch, n = action.shape
    low, high = -torch.ones(batch, n, dtype=action.dtype), torch.ones(batch, n, dtype=action.dtype)

    def call(a, g):
        return _solve_unsafe_only(_reporting(solve), a, g, h, soft=soft, rho=500.0, low=low, high=high)

    def forward():
        with torch.no_grad():
            return call(action, G)

    def forward_backward():
        a, g = action.clone().requires_grad_(), G.clone().requires_grad_()
        out = call(a, g)
        (out.action.sum() + out.slack.sum()).backward()

    flagged = int(forward().infeasible.sum())
    return _cpu_time(forward, reps) / batch * 1e6, _cpu_time(forward_backward, reps) / batch * 1e6, flagged


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", default="/work/batched_before.py", help="the old solver module's file")
    parser.add_argument("--reps", type=int, default=5, help="best of this many calls")
    parser.add_argument("--write", action="store_true", help="also write the section into docs/BENCHMARKS.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    before = _load_before(args.before).solve  # the old module's rho was against ||a - a0||^2: twice project's
    solvers = {"before": lambda *a, rho, **k: before(*a, rho=2.0 * rho, **k), "after": batched.solve}
    lines = [
        f"Command: `python -m safe_torchrl.bench.solver_before_after{' --write' if args.write else ''}` "
        f"(torch threads=1, least process CPU time of {args.reps} calls; both solvers in one process, alternating on the same "
        "problems; `before` = the single-module solver before the split, `after` = this package). "
        "Problems: the bench's `realistic_problems` (batch 100 = a collector's case, 80% of the actions "
        "already safe: only 20 instances reach the solver) and `tight_problems`. us per instance; flagged = "
        "instances flagged infeasible (hard: all of these are feasible, so every flag is false) or unsolved (soft).",
        "",
        "| family | agents (n, K) | problem | batch | before fwd | after fwd | before fwd+bwd | after fwd+bwd | "
        "speed-up fwd+bwd | flagged before / after |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    cases = [("realistic", agents, shape, soft, batch) for agents, shape in {3: (6, 6), 10: (20, 90)}.items()
             for soft in (False, True) for batch in (1024, 100)]
    cases += [("tight", 10, (20, 90), soft, 1024) for soft in (False, True)]
    for family, agents, (n, k), soft, batch in cases:
        if family == "tight":
            problems = tight_problems(batch, n, k)
        else:
            problems = realistic_problems(batch, n, k) if batch == 1024 else collector_problems(batch, n, k)
        cells = {name: measure(solve, *problems, soft, args.reps) for name, solve in solvers.items()}
        b, a = cells["before"], cells["after"]
        print(f"  {family} {agents} agents {'soft' if soft else 'hard'} batch {batch}: before {b[1]:.1f}, "
              f"after {a[1]:.1f} us fwd+bwd", file=sys.stderr, flush=True)
        lines.append(f"| {family} | {agents} ({n}, {k}) | {'soft' if soft else 'hard'} | {batch} | {b[0]:.1f} | "
                     f"{a[0]:.1f} | {b[1]:.1f} | {a[1]:.1f} | {b[1] / a[1]:.2f}x | {b[2]} / {a[2]} |")
    body = "\n".join(lines)
    print(f"## {TITLE}\n\n{body}\n")
    if args.write:
        write_section(TITLE, body)


if __name__ == "__main__":
    main()
