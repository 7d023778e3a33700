"""The layer's cost per env step as the team grows.

    python -m safe_torchrl.bench.scale RUN [--sizes 8 16 ... 512] [--envs 1] [--write]

Section "Deployment at scale": a deployable run (``env.observation=nearest``, a pairwise model;
:mod:`safe_torchrl.deploy`) is deployed at each team size with the soft layer, as
``evaluate --n-agents`` deploys it (the arena at the training density, each agent's k nearest
rows, the training team's actors tiled), and stepped ``--steps`` times after ``--warmup`` steps.
Per size, in milliseconds per env step (all ``--envs`` envs at once): VMAS's own step, the
actors, and the layer; the layer's time per agent (constant where the layer's cost is linear in
N) and its ratio to the env's step; and the layer on the same states with its QP solved whole,
as one dense problem over the 2N actions (the solver's split into independent blocks turned off),
whose factors grow as N^3 where the blocks grow as N.
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_torchrl.bench.constraint_model import _machine
from safe_torchrl.bench.projection import publish
from safe_torchrl.errors import SafeTorchRLError
from safe_torchrl.safety.solvers import batched

TITLE = "Deployment at scale"
SIZES = (8, 16, 32, 64, 128, 256, 512)


def step_times(run: Path, n_agents: int, envs: int, steps: int, warmup: int) -> dict:
    """Seconds per env step of VMAS, the actors and the soft layer, and of the layer with its QP
    solved whole (no split into blocks, :mod:`safe_torchrl.safety.solvers.blocks`) on the same
    states, for ``run`` deployed at ``n_agents`` with ``envs`` envs (means over ``steps`` steps
    after ``warmup``)."""
    from safe_torchrl.builders import build_env
    from safe_torchrl.evaluate import deploy_loaded, load_run
    from safe_torchrl.seeding import test_seed

    cfg, actor, layer = deploy_loaded(*load_run(run, strategy="soft"), n_agents, envs)
    env = build_env(cfg, num_envs=envs, seed=test_seed(cfg.seed), device=cfg.device)
    spent = {"env": 0.0, "actor": 0.0, "layer": 0.0, "whole": 0.0}
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for t in range(warmup + steps):
            if t >= warmup:  # the same step's layer with the QP solved whole, for the side-by-side column
                actor(td)
                with batched.solved_whole():
                    start = time.perf_counter()
                    layer(td.clone())
                    spent["whole"] += time.perf_counter() - start
            marks = [time.perf_counter()]
            actor(td)
            marks.append(time.perf_counter())
            layer(td)
            marks.append(time.perf_counter())
            _, td = env.step_and_maybe_reset(td)
            marks.append(time.perf_counter())
            if t >= warmup:
                for name, start, end in zip(("actor", "layer", "env"), marks, marks[1:]):
                    spent[name] += end - start
    env.close()
    return {name: seconds / steps for name, seconds in spent.items()}


def scale_table(args) -> str:
    lines = ["| agents | envs | VMAS step (ms) | actors (ms) | layer (ms) | layer per agent (ms) | layer / VMAS step "
             "| layer, QP whole (ms) | whole / split |",
             "|---|---|---|---|---|---|---|---|---|"]
    for n in args.sizes:
        s = step_times(Path(args.run), n, args.envs, args.steps, args.warmup)
        print(f"  {n} agents: env {1e3 * s['env']:.1f} ms, layer {1e3 * s['layer']:.1f} ms "
              f"(whole QP {1e3 * s['whole']:.1f} ms)", file=sys.stderr, flush=True)
        lines.append(f"| {n} | {args.envs} | {1e3 * s['env']:.1f} | {1e3 * s['actor']:.1f} | {1e3 * s['layer']:.1f} "
                     f"| {1e3 * s['layer'] / n:.3f} | {s['layer'] / s['env']:.2f}x | {1e3 * s['whole']:.1f} "
                     f"| {s['whole'] / s['layer']:.1f}x |")
    command = "python -m safe_torchrl.bench.scale " + shlex.join(sys.argv[1:] if args.argv is None else args.argv)
    return (f"`{command}` (the run's own soft layer; {args.steps} steps after {args.warmup} of warm-up, "
            f"means per env step; {_machine()}):\n\n" + "\n".join(lines))


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a deployable run directory (env.observation=nearest, a pairwise model)")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="team sizes (default 8 to 512)")
    parser.add_argument("--envs", type=int, default=1, help="envs stepped at once (default 1)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per size (default 20)")
    parser.add_argument("--warmup", type=int, default=60, help="untimed steps first, into the episode "
                        "where agents are closest (default 60)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--write", action="store_true", help=f"replace '## {TITLE}' in docs/BENCHMARKS.md")
    args = parser.parse_args(argv)
    args.argv = argv
    if min(args.sizes) < 2 or args.envs < 1 or args.steps < 1 or args.warmup < 0:
        parser.error(f"--sizes {args.sizes}, --envs {args.envs}, --steps {args.steps}, --warmup {args.warmup}: "
                     "use sizes >= 2, at least 1 env and 1 step, and warmup >= 0")
    torch.set_num_threads(args.threads)
    try:
        body = scale_table(args)
    except (SafeTorchRLError, ValueError) as error:  # not a run, not deployable, a size it refuses
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    publish(TITLE, body, args.write)
    return body


if __name__ == "__main__":
    main()
