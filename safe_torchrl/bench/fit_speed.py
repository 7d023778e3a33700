"""Time and accuracy of the constraint-model fit at paper scale: ``python -m safe_torchrl.bench.fit_speed [--write]``.

Collects the data set D as ``experiment=paper_ui`` does (5000 episodes x 199 random-policy steps,
500 envs, safe initialization, seed 0), then fits the per-pair model with drift on that one
data set with the paper's settings (batch 256, lr 5e-4, 100 epochs, the last weights), with ours
(``conf/safety/soft.yaml``: lr 2e-3, early stopping with patience 5) and with ours at batch 1024
(faster per epoch, but fewer steps per epoch: under ``experiment=default``'s 20-epoch cap it fits
worse, see docs/NOTES.md), one torch thread each, and reports each fit's wall time, epochs and validation accuracy.
``--episodes`` and ``--epochs`` shrink it for a quick look.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

from safe_torchrl.bench.projection import publish
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs import make_env
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model
from safe_torchrl.seeding import rng_preserved, seed_everything

VARIANTS = {"paper (batch 256, lr 5e-4, 100 epochs)": dict(batch_size=256, lr=5e-4, patience=None),
            "ours (batch 256, lr 2e-3, patience 5)": dict(batch_size=256, lr=2e-3, patience=5),
            "batch 1024, lr 2e-3, patience 5": dict(batch_size=1024, lr=2e-3, patience=5)}


def fit_speed(args) -> tuple[str, str]:
    torch.set_num_threads(1)
    start = time.perf_counter()
    with rng_preserved():
        seed_everything(0)
        env = make_env(min(500, args.episodes), max_steps=199, seed=0, init="safe", disturbance=0.0, n_agents=3)
        data = collect_random_transitions(env, args.episodes, 199)
    data_s = time.perf_counter() - start
    constraint = CollisionAvoidance(3, 0.35, agent_radius=0.15)
    rows = []
    for name, settings in VARIANTS.items():
        start = time.perf_counter()
        _, report = fit_constraint_model(data, constraint, drift=True, epochs=args.epochs, seed=0, threads=1,
                                         progress=False,
                                         **settings)
        fit_s = time.perf_counter() - start
        rows.append((name, fit_s, report))
        print(f"  {name}: {fit_s:.1f} s, {report.epochs} epochs, val_within_tol {report.val_within_tol:.4f}",
              file=sys.stderr, flush=True)
    lines = [
        "Command: `python -m safe_torchrl.bench.fit_speed" + (f" --episodes {args.episodes}" if args.episodes != 5000
                                                              else "")
        + (f" --epochs {args.epochs}" if args.epochs != 100 else "") + (" --write" if args.write else "")
        + f"`; one torch thread; load average before the run {args.load:.1f} on {os.cpu_count()} cores.  ",
        f"The data set D as `experiment=paper_ui` collects it: {len(data)} random-policy transitions in "
        f"{data_s:.1f} s; the per-pair model with drift (margin 0.35), fitted on that one data set. "
        "`val_within_tol`: share of validation (transition, constraint) pairs predicted within 0.01.",
        "",
        "| fit | wall s | data + fit s | epochs run | weights kept | val MSE | val_within_tol |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, fit_s, r in rows:
        kept = f"epoch {r.best_epoch}" if r.best_epoch else "the last"
        lines.append(f"| {name} | {fit_s:.1f} | {data_s + fit_s:.1f} | {r.epochs} | {kept} | {r.val_mse:.3e} | "
                     f"{r.val_within_tol:.4f} |")
    return "Constraint-model fit", "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5000, help="episodes of the data set (the paper: 5000)")
    parser.add_argument("--epochs", type=int, default=100, help="the most epochs of each fit (the paper: 100)")
    parser.add_argument("--write", action="store_true", help="also write the section into docs/BENCHMARKS.md")
    args = parser.parse_args(argv)
    args.load = os.getloadavg()[0]
    publish(*fit_speed(args), args.write)


if __name__ == "__main__":
    main()
