"""Benchmark of the safety projection: ``python -m safe_torchrl.bench.projection [--quick] [--write]``.

Each section measures one thing and prints a markdown table; with ``--write`` it also
replaces its own ``## <title>`` section of ``docs/BENCHMARKS.md`` (other sections are kept). ``main``
runs the list ``SECTIONS``; a new section is a function ``(args) -> (title, markdown)``
appended to it.

Section "Projection solvers": per-instance microseconds of ``project`` forward and
forward+backward for each backend, at several batch sizes, for 3 agents (n=6, K=6)
and 10 agents (n=20, K=90), hard and soft, per problem family (``FAMILIES``): problems
shaped like the real ones (``realistic_problems``: box [-1, 1], small constraint gradients,
a mix of active and inactive rows, hard problems feasible) and tight generic ones
(``tight_problems``: Gaussian rows, half of them within 1e-3 of a feasible point), so that
no number depends on one generator.

Section "Collector throughput": frames/s of a TorchRL ``Collector`` with the soft
layer (each backend) against none, at 60 and 600 envs, safe and unsafe starts.

Section "Differentiable layer in the actor loss": one MADDPG actor update with the
layer inside the loss (``safety.differentiable=true``) against one without.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import platform
import re
import sys
import time
from pathlib import Path

import torch

from safe_torchrl.safety import project

BENCHMARKS_MD = Path(__file__).resolve().parents[2] / "docs" / "BENCHMARKS.md"
AGENTS = {3: (6, 6), 10: (20, 90)}  # agents -> (n = 2 * agents, K = agents * (agents - 1))
BATCHES = (1, 64, 1024, 4096)
BACKENDS = ("batched", "cvxpylayers")


def realistic_problems(batch: int, n: int, k: int, seed: int = 0):
    """(action, G, h) like the navigation task's: rows of norm ~0.01, about half active.

    A point ``p`` inside the box satisfies every row (so hard problems are feasible);
    half the rows pass within 1e-3 of it, the others are loose; the proposed action
    is ``p`` plus noise, so several rows are violated by it.
    """
    gen = torch.Generator().manual_seed(seed)
    p = torch.rand(batch, n, generator=gen, dtype=torch.float64) * 1.6 - 0.8
    G = 0.0075 * torch.randn(batch, k, n, generator=gen, dtype=torch.float64)
    near = torch.rand(batch, k, generator=gen, dtype=torch.float64) < 0.5
    slack = torch.where(near, 1e-3 * torch.rand(batch, k, generator=gen, dtype=torch.float64),
                        0.02 * torch.rand(batch, k, generator=gen, dtype=torch.float64))
    h = torch.einsum("bkn,bn->bk", G, p) + slack
    action = (p + 0.6 * torch.randn(batch, n, generator=gen, dtype=torch.float64)).clamp(-1.3, 1.3)
    return action, G, h


def tight_problems(batch: int, n: int, k: int, seed: int = 0):
    """(action, G, h) with Gaussian rows through a point ``p`` of the box [-1, 1]: half of them
    with gaps up to 1e-3 (in units of the row's norm), the rest up to 1; the action is ``p`` plus
    N(0, 1) noise. Hard problems are feasible (``p``), many rows active and near-active: the
    generic case the solver was not tuned on (before, half of these were flagged infeasible)."""
    gen = torch.Generator().manual_seed(seed)
    p = torch.rand(batch, n, generator=gen, dtype=torch.float64) * 1.8 - 0.9
    G = torch.randn(batch, k, n, generator=gen, dtype=torch.float64)
    near = torch.rand(batch, k, generator=gen, dtype=torch.float64) < 0.5
    gap = torch.where(near, 1e-3 * torch.rand(batch, k, generator=gen, dtype=torch.float64),
                      torch.rand(batch, k, generator=gen, dtype=torch.float64))
    h = torch.einsum("bkn,bn->bk", G, p) + gap * torch.linalg.vector_norm(G, dim=-1)
    action = p + torch.randn(batch, n, generator=gen, dtype=torch.float64)
    return action, G, h


FAMILIES = {"realistic": realistic_problems, "tight": tight_problems}
TIGHT_BATCHES = (64, 1024)  # the second family at fewer batch sizes (cvxpylayers' time)


def _command(args) -> str:
    """The command line that produced a section."""
    return ("python -m safe_torchrl.bench.projection" + (" --quick" if args.quick else "")
            + (f" --only {args.only}" if args.only else "") + (f" --threads {args.threads}" if args.threads != 1 else "")
            + (" --write" if getattr(args, "write", False) else ""))


def _time(fn, reps: int, warm_up: bool = True, clock=time.perf_counter) -> float:
    """Best time of ``reps`` calls (after one warm-up call unless told not), seconds, by ``clock``
    (wall time by default; ``time.process_time`` for this process's CPU time)."""
    if warm_up:
        fn()
    best = float("inf")
    for _ in range(reps):
        start = clock()
        fn()
        best = min(best, clock() - start)
    return best


SINGLES = 8  # batch 1 is timed on this many different problems, one call each, averaged


def measure(backend: str, batch: int, n: int, k: int, soft: bool, reps: int, warm_up: bool = True,
            family: str = "realistic") -> tuple[float, float]:
    """Per-instance microseconds (forward, forward+backward) of ``project`` with ``backend`` on
    problems of ``family`` (a key of ``FAMILIES``).

    At batch 1 one problem would decide the number by its difficulty alone, so ``SINGLES``
    problems are solved one call at a time and the time is their mean.
    """
    calls = SINGLES if batch == 1 else 1
    action, G, h = FAMILIES[family](batch * calls, n, k)
    problems = [(action[i:i + batch], G[i:i + batch], h[i:i + batch]) for i in range(0, batch * calls, batch)]

    def forward():
        with torch.no_grad():
            for a, g, b in problems:
                project(a, g, b, soft=soft, low=-1.0, high=1.0, solver=backend)

    def forward_backward():
        for a, g, b in problems:
            a = a.clone().requires_grad_()
            g = g.clone().requires_grad_()
            out = project(a, g, b, soft=soft, low=-1.0, high=1.0, solver=backend)
            (out.action.sum() + out.slack.sum()).backward()

    instances = batch * calls
    return (_time(forward, reps, warm_up) / instances * 1e6, _time(forward_backward, reps, warm_up) / instances * 1e6)


def best_thread_count(quick: bool, reps: int) -> tuple[int, dict]:
    """Time the batched backend (fwd+bwd, soft) at 1 and 2 torch threads; return the faster.

    Full run: 3 agents at batch 4096 and 10 agents at 1024; --quick: 3 agents at 1024 only.
    """
    cases = {3: 1024} if quick else {3: 4096, 10: 1024}
    timings = {}
    for threads in (1, 2):
        if threads > (os.cpu_count() or 1):
            continue
        torch.set_num_threads(threads)
        timings[threads] = {agents: measure("batched", batch, *AGENTS[agents], True, reps, warm_up=not quick)[1]
                            for agents, batch in cases.items()}
    best = min(timings, key=lambda t: sum(timings[t].values()))
    torch.set_num_threads(best)
    return best, timings


def projection_solvers(args) -> tuple[str, str]:
    """The solver micro-benchmark section."""
    reps = 1 if args.quick else 3
    threads, thread_timings = best_thread_count(args.quick, reps)
    rows = []
    for family, agents, (n, k), soft, batch in (
            (family, agents, shape, soft, batch) for family in FAMILIES for agents, shape in AGENTS.items()
            for soft in (False, True) for batch in (BATCHES if family == "realistic" else TIGHT_BATCHES)):
        cells = {}
        for backend in BACKENDS:
            # cvxpylayers costs ~2-15 ms an instance; --quick keeps it to small batches,
            # and skips 10 agents at batch 4096 for both backends.
            if args.quick and ((backend == "cvxpylayers" and batch > 64) or (agents == 10 and batch == 4096)):
                cells[backend] = None
                continue
            if backend == "cvxpylayers" and batch >= 1024 and agents == 10:
                b_reps = 1
            else:
                b_reps = reps
            warm = not (args.quick and backend == "batched" and batch >= 1024)
            cells[backend] = measure(backend, batch, n, k, soft, b_reps, warm_up=warm, family=family)
            print(f"  {family} {agents} agents {'soft' if soft else 'hard'} batch {batch} {backend}: "
                  f"{cells[backend][0]:.1f} / {cells[backend][1]:.1f} us", file=sys.stderr, flush=True)
        rows.append((family, agents, n, k, soft, batch, cells))
    lines = [
        f"Command: `{_command(args)}`  ",
        f"Date: {datetime.date.today().isoformat()}; machine: {platform.machine()} {platform.processor() or platform.platform()}, "
        f"os.cpu_count()={os.cpu_count()}, torch {torch.__version__}, torch threads={threads} "
        "(batched fwd+bwd soft, us/instance, "
        + ", ".join(f"{t} thread{'s' if t > 1 else ''}: " + " / ".join(f"{a} agents {v:.1f}" for a, v in vals.items())
                    for t, vals in thread_timings.items())
        + f"; the faster, {threads}, is used below).  ",
        f"Repetitions: best of {reps}{' (cvxpylayers at 10 agents and batch >= 1024: 1)' if not args.quick else ''}; "
        f"batch 1 is the mean over {SINGLES} different problems, one call each. "
        "Families: `realistic` (box [-1, 1], rows of norm ~0.01, about half of them active) and `tight` "
        "(Gaussian rows, half within 1e-3 of a feasible point, action = that point + N(0, 1)); hard ones "
        "feasible; rho = 1000.",
        "",
        "| family | agents (n, K) | problem | batch | batched fwd us | batched fwd+bwd us | cvxpylayers fwd us | cvxpylayers fwd+bwd us | speed-up fwd+bwd |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for family, agents, n, k, soft, batch, cells in rows:
        b, c = cells["batched"], cells["cvxpylayers"]
        skipped = "skipped (--quick)"
        fmt = lambda cell, i: f"{cell[i]:.1f}" if cell else skipped  # noqa: E731
        ratio = f"{c[1] / b[1]:.1f}x" if b and c else "-"
        lines.append(f"| {family} | {agents} ({n}, {k}) | {'soft' if soft else 'hard'} | {batch} | {fmt(b, 0)} | {fmt(b, 1)} | "
                     f"{fmt(c, 0)} | {fmt(c, 1)} | {ratio} |")
    return "Projection solvers", "\n".join(lines)


def _collector_fps(num_envs: int, layer, steps: int, init: str = "safe", n_agents: int = 3) -> tuple[float, float]:
    """Frames/s of a TorchRL Collector on navigation with an untrained MADDPG actor (+ layer),
    and the share of actions the layer changed (0 without a layer)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector

    from safe_torchrl import keys
    from safe_torchrl.envs import make_env
    from safe_torchrl.algorithms.common import make_actor

    env = make_env(num_envs, seed=0, init=init, n_agents=n_agents)
    torch.manual_seed(0)  # the same actor for every backend
    actor = make_actor(n_agents, env.observation_spec[("agents", "observation")].shape[-1], 2, [100, 100])
    policy = TensorDictSequential(actor, *([layer] if layer is not None else []))
    frames = num_envs * steps
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=4 * frames,
                          auto_register_policy_transforms=False)  # nothing here needs is_init
    times, changed = [], []
    start = time.perf_counter()
    for batch in collector:  # the first batch is a warm-up
        times.append(time.perf_counter() - start)
        if layer is not None:
            changed.append(float((batch[keys.INTERVENTION] > 0).double().mean()))
        start = time.perf_counter()
    collector.shutdown()
    return frames / min(times[1:]), (sum(changed[1:]) / len(changed[1:]) if changed else 0.0)


def _small_constraint_model():
    """A 3-agent constraint model fitted on a small random data set, and its constraints."""
    from safe_torchrl.constraints import CollisionAvoidance
    from safe_torchrl.envs import make_env
    from safe_torchrl.safety.data import collect_random_transitions
    from safe_torchrl.safety.fit import fit_constraint_model

    constraint = CollisionAvoidance(3, 0.33, agent_radius=0.15)
    data = collect_random_transitions(make_env(100, max_steps=50, seed=1), 100, 50)
    model, _ = fit_constraint_model(data, constraint, epochs=2, threads=None, progress=False)
    return model, constraint


def collector_throughput(args) -> tuple[str, str]:
    """Safe collection against unconstrained collection, 3 agents, soft layer."""
    from safe_torchrl.safety.layer import SafetyLayer

    model, constraint = _small_constraint_model()
    steps = 5 if args.quick else 20
    rows = []
    for num_envs, init in ((60, "safe"), (600, "safe"), (600, "unsafe")):
        none, _ = _collector_fps(num_envs, None, steps, init)
        cells = {}
        for backend in BACKENDS:
            layer = SafetyLayer(model, constraint, soft=True, solver=backend)
            cells[backend] = _collector_fps(num_envs, layer, steps, init)
            print(f"  collector {num_envs} envs init={init} {backend}: {cells[backend][0]:.0f} frames/s "
                  f"(none {none:.0f}), {cells[backend][1]:.1%} of actions changed", file=sys.stderr, flush=True)
        rows.append((num_envs, init, none, cells))
    lines = [
        f"Command: `{_command(args)}`; "
        f"torch threads={torch.get_num_threads()}.  ",
        "TorchRL `Collector` on navigation (3 agents), untrained MADDPG actor, `frames_per_batch` = envs x "
        f"{steps} steps, best of 3 batches after a warm-up; soft layer "
        "(rho 1000, margin 0.33) with a constraint model fitted on a small random data set. `init=unsafe` "
        "starts the agents close together (the paper's UI case), so the layer changes many more actions. "
        "An action whose clip already satisfies every row is returned without a solve (both backends), so "
        "the share of actions the layer changed is printed beside each ratio.",
        "",
        "| envs | init | safety=none frames/s | " + " | ".join(
            f"soft, {b} frames/s | ratio to none | actions changed" for b in BACKENDS) + " |",
        "|---|---|---|" + "---|---|---|" * len(BACKENDS),
    ]
    for num_envs, init, none, cells in rows:
        lines.append(f"| {num_envs} | {init} | {none:.0f} | " + " | ".join(
            f"{cells[b][0]:.0f} | {cells[b][0] / none:.2f}x | {cells[b][1]:.1%}" for b in BACKENDS) + " |")
    return "Collector throughput", "\n".join(lines)


def many_agent_collector(args) -> tuple[str, str]:
    """Safe collection at 20 agents: every pair's rows against neighbour rows, against none."""
    from safe_torchrl.constraints import CollisionAvoidance
    from safe_torchrl.envs import make_env
    from safe_torchrl.safety.data import collect_random_transitions
    from safe_torchrl.safety.fit import fit_constraint_model
    from safe_torchrl.safety.layer import SafetyLayer
    from safe_torchrl.safety.solvers import batched

    n_agents, num_envs = 20, 100
    steps = 5 if args.quick else 20
    data = collect_random_transitions(make_env(100, max_steps=50, seed=1), 100, 50)  # 3 agents
    model, _ = fit_constraint_model(data, CollisionAvoidance(3, 0.33), kind="pairwise", hidden=64, drift=True,
                                    epochs=2, threads=None, progress=False)
    variants = [("every ordered pair", {}), ("4 nearest", {"neighbours_k": 4}),
                ("4 nearest, QP solved whole (no blocks)", {"neighbours_k": 4}),
                ("4 nearest, unordered", {"neighbours_k": 4, "unordered": True})]
    none, _ = _collector_fps(num_envs, None, steps, n_agents=n_agents)
    rows = []
    for name, kwargs in variants:
        constraint = CollisionAvoidance(n_agents, 0.33, agent_radius=0.15, **kwargs)
        layer = SafetyLayer(model, constraint, soft=True, decay=0.5, error_margin=0.02)
        # "no blocks": the solver's split into independent blocks off, side by side
        with batched.solved_whole() if "no blocks" in name else contextlib.nullcontext():
            fps, changed = _collector_fps(num_envs, layer, steps, n_agents=n_agents)
        rows.append((name, constraint.num_constraints, fps, changed))
        print(f"  collector {n_agents} agents, {name} (K={constraint.num_constraints}): {fps:.0f} frames/s "
              f"(none {none:.0f}), {changed:.1%} of actions changed", file=sys.stderr, flush=True)
    lines = [
        f"Command: `{_command(args)}`; torch threads={torch.get_num_threads()}.  ",
        f"TorchRL `Collector` on navigation with {n_agents} agents (arena half width "
        f"{(n_agents / 3) ** 0.5:.2f}, the paper's density), {num_envs} envs, untrained MADDPG actor, "
        f"`frames_per_batch` = envs x {steps} steps, best of 3 batches after a warm-up; soft layer (our rows: "
        "decay 0.5, reserve 0.02) with a pairwise constraint model fitted on 3 agents (small random data set), "
        "batched solver. The action has n = 40 dimensions.",
        "",
        "| rows | K per env | frames/s | ratio to safety=none | actions changed |",
        "|---|---|---|---|---|",
        f"| safety=none | - | {none:.0f} | 1.00x | - |",
    ]
    for name, k, fps, changed in rows:
        lines.append(f"| {name} | {k} | {fps:.0f} | {fps / none:.2f}x | {changed:.1%} |")
    return "Collector throughput at 20 agents", "\n".join(lines)


def actor_update_inputs(batch: int):
    """(data, actor, critic) of the actor-update benchmarks: ``init=unsafe`` start states (agents
    close together: many rows projected) with uniform replay actions, and untrained 3-agent MADDPG
    networks (actors 100x100, critics 500x500), the same on every call."""
    from safe_torchrl import keys
    from safe_torchrl.envs import make_env
    from safe_torchrl.algorithms.common import make_actor
    from safe_torchrl.algorithms.maddpg import make_critic

    data = make_env(batch, seed=0, init="unsafe").reset()
    gen = torch.Generator().manual_seed(0)
    data.set(keys.ACTION, torch.rand(batch, 3, 2, generator=gen) * 2 - 1)
    obs_dim = data[keys.OBSERVATION].shape[-1]
    torch.manual_seed(0)
    return data, make_actor(3, obs_dim, 2, [100, 100]), make_critic(3, obs_dim, 2, [500, 500])


def differentiable_actor_loss(args) -> tuple[str, str]:
    """One MADDPG actor update with the differentiable soft layer inside the loss, against none."""
    from safe_torchrl import keys
    from safe_torchrl.algorithms.maddpg import make_loss
    from safe_torchrl.safety.layer import SafetyLayer

    model, constraint = _small_constraint_model()
    batches = (128,) if args.quick else (128, 1024)
    reps = 1 if args.quick else 3
    rows = []
    for batch in batches:
        data, actor, critic = actor_update_inputs(batch)
        cells, changed = {}, None
        for backend in (None, *BACKENDS):
            projection = None
            if backend is not None:
                projection = SafetyLayer(model, constraint, soft=True, solver=backend, differentiable=True)
            loss = make_loss(actor, critic, gamma=0.99, action_projection=projection)

            def update():
                value, _ = loss.loss_actor(data.clone())
                value.backward()

            cells[backend] = _time(update, reps) * 1e3
            if projection is not None and changed is None:
                with torch.no_grad():
                    rows_td = data.clone()
                    projection(rows_td)
                changed = float((rows_td[keys.INTERVENTION] > 0).double().mean())
            print(f"  actor loss batch {batch} {backend or 'none'}: {cells[backend]:.1f} ms", file=sys.stderr, flush=True)
        rows.append((batch, cells, changed))
    lines = [
        f"Command: `{_command(args)}`; "
        f"torch threads={torch.get_num_threads()}; best of {reps}.  ",
        "One MADDPG actor update (`MADDPGLoss.loss_actor` and its backward; 3 agents, actors 100x100, "
        "critics 500x500, untrained) on a batch of `init=unsafe` start states with uniform replay actions, "
        "without a projection and with the soft layer projecting each critic's joint action "
        "(`safety.differentiable=true`: batch x 3 projections). For scale: the share of the batch's replay "
        "joint actions the layer changes.",
        "",
        "| batch | no projection ms | " + " | ".join(f"{b} ms | ratio to none" for b in BACKENDS)
        + " | replay actions changed |",
        "|---|---|" + "---|---|" * len(BACKENDS) + "---|",
    ]
    for batch, cells, changed in rows:
        lines.append(f"| {batch} | {cells[None]:.1f} | " + " | ".join(
            f"{cells[b]:.1f} | {cells[b] / cells[None]:.1f}x" for b in BACKENDS) + f" | {changed:.1%} |")
    return "Differentiable layer in the actor loss", "\n".join(lines)


SECTIONS = [projection_solvers, collector_throughput, many_agent_collector, differentiable_actor_loss]


def write_section(title: str, body: str, path: Path | None = None) -> None:
    """Replace (or append) the ``## title`` section of ``path`` (default docs/BENCHMARKS.md)."""
    path = BENCHMARKS_MD if path is None else path
    path.parent.mkdir(parents=True, exist_ok=True)
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    section = f"## {title}\n\n{body}\n"
    pattern = re.compile(rf"^## {re.escape(title)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section + "\n", text).rstrip() + "\n"
    else:
        text = text.rstrip() + "\n\n" + section
    path.write_text(text)


def publish(title: str, body: str, write: bool) -> None:
    """Print a section; with ``write`` also replace it in docs/BENCHMARKS.md."""
    print(f"## {title}\n\n{body}\n")
    if write:
        write_section(title, body)


def run_sections(sections, argv, description: str, quick_help: str) -> None:
    """The command line of a benchmark made of sections (``--quick``, ``--threads``, ``--only``,
    ``--write``): run each (or the one named), print it, write it with ``--write``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the solver section measures 1 vs 2)")
    parser.add_argument("--only", choices=[s.__name__ for s in sections], help="run one section")
    parser.add_argument("--write", action="store_true",
                        help=f"also write each section into {BENCHMARKS_MD} (default: print only)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    for section in sections:
        if not args.only or section.__name__ == args.only:
            publish(*section(args), args.write)


def main(argv=None) -> None:
    run_sections(SECTIONS, argv, __doc__.splitlines()[0], "one repetition, cvxpylayers only up to batch 64 (< 1 min)")

if __name__ == "__main__":
    main()
