"""How well the learned constraint model predicts the next distances, with and without drift.

Collects the data set D from a uniform-random policy (the paper's sizes by
default: 5000 episodes x 199 transitions, safe initialization, no disturbance),
fits the constraint model once with ``drift=False`` (the paper's
c(x') ~ c(x) + g(x)^T a) and once with ``drift=True`` (+ drift(x)), and reports for
each: the validation MSE of Eq. (2) (mean and per constraint), the share of
validation (transition, constraint) pairs whose next distance is predicted within
``tol`` (and, for scale, the same share for the naive c(x') = c(x)) and the fit's
wall time. Prints the table; ``--write`` also writes it to ``docs/CONSTRAINT_MODEL.md``.

    python -m safe_torchrl.bench.constraint_model --write         # paper size, into the docs
    python -m safe_torchrl.bench.constraint_model --episodes 200 --epochs 5   # quick, print only
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import torch

from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs import make_env
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), Python {platform.python_version()}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=5000, help="random-policy episodes in D (paper: 5000)")
    parser.add_argument("--steps", type=int, default=199, help="transitions per episode (paper: 199)")
    parser.add_argument("--epochs", type=int, default=100, help="training epochs (paper: 100)")
    parser.add_argument("--num-envs", type=int, default=1000, help="vectorized envs while collecting")
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--margin", type=float, default=0.33)
    parser.add_argument("--tol", type=float, default=0.01, help="tolerance on the predicted next distance")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (small nets: 1 is fastest)")
    parser.add_argument("--out", default="docs/CONSTRAINT_MODEL.md", help="where --write puts the markdown report")
    parser.add_argument("--write", action="store_true", help="also write the report to --out (default: print only)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    t0 = time.perf_counter()
    env = make_env(min(args.num_envs, args.episodes), n_agents=args.n_agents, init="safe", disturbance=0.0,
                   max_steps=args.steps + 1, seed=args.seed)
    data = collect_random_transitions(env, args.episodes, args.steps)
    collect_s = time.perf_counter() - t0
    env.close()
    print(f"collected {len(data)} transitions in {collect_s:.1f} s", flush=True)

    constraint = CollisionAvoidance(args.n_agents, args.margin)
    results = {}
    for drift in (False, True):
        t0 = time.perf_counter()
        _, report = fit_constraint_model(data, constraint, drift=drift, epochs=args.epochs, tol=args.tol,
                                         seed=args.seed, threads=None, progress=False)
        wall = time.perf_counter() - t0
        results[drift] = (report, wall)
        print(f"drift={drift}: val MSE {report.val_mse:.3e}, within {args.tol}: {report.val_within_tol:.4f} "
              f"(naive c(x')=c(x): {report.hold_within_tol:.4f}), fit {wall:.0f} s", flush=True)

    text = _report(args, argv, len(data), collect_s, results)
    print(text)
    if args.write:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return results


def _report(args, argv, num_transitions: int, collect_s: float, results: dict) -> str:
    command = "python -m safe_torchrl.bench.constraint_model " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    k = args.n_agents * (args.n_agents - 1)
    paper = args.episodes == 5000 and args.steps == 199 and args.epochs == 100
    lines = [
        "# Constraint model: how well c(x') is predicted",
        "",
        f"- Command: `{command.strip()}`",
        f"- Date: {datetime.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}",
        f"- Machine: {_machine()}",
        f"- Data set D: {args.episodes} random-policy episodes x {args.steps} transitions = {num_transitions} "
        f"transitions ({args.n_agents} agents, safe init, no disturbance, actions uniform in [-1, 1]), "
        f"collected in {collect_s:.0f} s on {min(args.num_envs, args.episodes)} vectorized envs; "
        f"10% held out for validation.",
        f"- Fit: {k} sensitivity nets (joint state -> 10 ReLU -> joint action [+1 drift output]), Adam lr 5e-4, "
        f"batch 256, {args.epochs} epochs" + (" (the paper's sizes)." if paper else
                                               " (smaller than the paper's 5000 x 199, 100 epochs)."),
        f"- 'within {args.tol}': share of validation (transition, constraint) pairs whose next centre distance "
        "is predicted within that tolerance; 'naive' is the same share for c(x') = c(x).",
        "",
        f"| variant | val MSE (mean) | within {args.tol} | naive within {args.tol} | train MSE | fit wall time |",
        "|---|---|---|---|---|---|",
    ]
    for drift, (r, wall) in results.items():
        name = "drift=True: c(x) + drift(x) + g(x)^T a" if drift else "drift=False (paper): c(x) + g(x)^T a"
        lines.append(f"| {name} | {r.val_mse:.3e} | {r.val_within_tol:.4f} | {r.hold_within_tol:.4f} | "
                     f"{r.train_mse:.3e} | {wall:.0f} s |")
    lines += ["", "Validation MSE per constraint (ordered pairs (i, j), row-major):", "",
              "| variant | " + " | ".join(f"c{j}" for j in range(k)) + " |",
              "|---|" + "---|" * k]
    for drift, (r, _) in results.items():
        lines.append(f"| drift={drift} | " + " | ".join(f"{v:.3e}" for v in r.val_mse_per_constraint) + " |")
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
