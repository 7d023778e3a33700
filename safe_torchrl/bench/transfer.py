"""Does a pairwise constraint model fitted on 3 agents serve 10 and 20? Its prediction error per team size.

For each team size N (default 3, 10, 20) this collects a random-policy data set (safe
init, no disturbance, the arena that keeps the paper's density) and a separate test set,
fits a per-pair model (the paper's: one network per ordered pair on the joint state) and a
pairwise model on that N, and evaluates them and the pairwise model fitted on 3 agents on
N's test set. Reported per (model, N): the mean squared error of the next distance over all
ordered pairs, the share predicted within ``tol``, and, where it matters, over pairs closer
than ``margin + 0.1``: the RMSE and the 99th percentile of the over-estimate (predicted
minus true next distance: the direction that lets a collision through). Every fit uses the
same epochs; the other teams' own fits use fewer episodes (``--own-episodes``). Prints the
table; ``--write`` writes it to ``docs/PAIRWISE_MODEL.md``.

    python -m safe_torchrl.bench.transfer --write
    python -m safe_torchrl.bench.transfer --teams 3 5 --episodes 40 --epochs 2   # quick, print only
"""
from __future__ import annotations

import argparse
import datetime
import shlex
import sys
import time
from pathlib import Path

import torch

from safe_torchrl.bench.constraint_model import _machine
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs import make_env
from safe_torchrl.envs.navigation import arena_half_width
from safe_torchrl.safety.data import Transitions, collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model


def _data(n_agents: int, episodes: int, steps: int, seed: int) -> Transitions:
    env = make_env(min(episodes, 200), n_agents=n_agents, max_steps=steps + 1, seed=seed)
    data = collect_random_transitions(env, episodes, steps)
    env.close()
    return data


@torch.no_grad()
def prediction_error(model, data: Transitions, margin: float, tol: float, chunk: int = 2048) -> dict:
    """Errors of the predicted next distance over every ordered pair of ``data``."""
    constraint = CollisionAvoidance(data.n_agents, margin)
    errors, near = [], []
    for start in range(0, len(data), chunk):
        sl = slice(start, start + chunk)
        obs, next_obs = data.agent_view(data.state[sl]), data.agent_view(data.next_state[sl])
        signal = constraint.signal(obs)
        predicted = model.predict(obs, signal, data.action[sl], constraint.rows(obs))
        errors.append(constraint.signal(next_obs) - predicted)  # = predicted minus true next distance
        near.append(-signal < margin + 0.1)
    error, near = torch.cat(errors), torch.cat(near)
    close = error[near]
    return {"mse": error.pow(2).mean().item(), "within": (error.abs() < tol).float().mean().item(),
            "near_rmse": close.pow(2).mean().sqrt().item() if close.numel() else float("nan"),
            "near_over_p99": close.quantile(0.99).item() if close.numel() else float("nan"),
            "near_pairs": int(close.numel())}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teams", type=int, nargs="+", default=[3, 10, 20], help="team sizes (the first is the fit's)")
    parser.add_argument("--episodes", type=int, default=200, help="random-policy episodes of the first team's fits")
    parser.add_argument("--own-episodes", type=int, default=50,
                        help="random-policy episodes of the other teams' own fits (each holds N(N-1) pair samples)")
    parser.add_argument("--test-episodes", type=int, default=50, help="random-policy episodes per test set")
    parser.add_argument("--steps", type=int, default=199, help="transitions per episode")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--margin", type=float, default=0.33)
    parser.add_argument("--tol", type=float, default=0.01)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--skip-per-pair-above", type=int, default=20,
                        help="no per-pair fit for teams larger than this (its cost grows with N^3)")
    parser.add_argument("--out", default="docs/PAIRWISE_MODEL.md")
    parser.add_argument("--write", action="store_true", help="also write the report to --out")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    def fit(data, kind):
        t0 = time.perf_counter()
        model, _ = fit_constraint_model(data, CollisionAvoidance(data.n_agents, args.margin), kind=kind,
                                        hidden=64 if kind == "pairwise" else 10, drift=True, epochs=args.epochs,
                                        seed=0, threads=None, progress=False)
        return model, time.perf_counter() - t0

    base_n = args.teams[0]
    base, base_s = fit(_data(base_n, args.episodes, args.steps, seed=0), "pairwise")
    rows = []
    for n in args.teams:
        test = _data(n, args.test_episodes, args.steps, seed=1000 + n)
        candidates = [(f"pairwise, fitted on {base_n}", base, base_s)]
        train = _data(n, args.own_episodes, args.steps, seed=n) if n != base_n else None
        kinds = ["pairwise"] if n != base_n else []
        kinds += ["per_pair"] if n <= args.skip_per_pair_above else []
        for kind in kinds:
            model, seconds = fit(train if train is not None else _data(n, args.episodes, args.steps, seed=0), kind)
            candidates.append((f"{kind}, fitted on {n}", model, seconds))
        for name, model, seconds in candidates:
            row = {"n_agents": n, "model": name, "fit_s": seconds, **prediction_error(model, test, args.margin,
                                                                                        args.tol)}
            rows.append(row)
            print(f"N={n:3d} {name:24s} mse {row['mse']:.3e} within {row['within']:.3f} near-margin rmse "
                  f"{row['near_rmse']:.4f} over-p99 {row['near_over_p99']:.4f} ({row['near_pairs']} pairs) "
                  f"fit {seconds:.0f} s", flush=True)
    text = _report(args, argv, rows)
    print(text)
    if args.write:
        Path(args.out).write_text(text)
    return rows


def _report(args, argv, rows: list[dict]) -> str:
    command = "python -m safe_torchrl.bench.transfer " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    lines = [
        "# The pairwise constraint model across team sizes",
        "",
        f"- Command: `{command.strip()}`",
        f"- Date: {datetime.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}",
        f"- Machine: {_machine()}",
        f"- Fits on {args.teams[0]} agents: {args.episodes} random-policy episodes x {args.steps} transitions; fits on "
        f"the other teams: {args.own_episodes} episodes (a transition of N agents holds N(N-1) pair samples, so "
        "these still see more pair samples, but each per-pair network fewer transitions). All: safe init, no "
        f"disturbance, {args.epochs} epochs, Adam 5e-4, batch 256 transitions, drift on; per-pair: 10 hidden "
        "units per network (the paper's), pairwise: one network, 2 x 64 hidden units.",
        f"- Test sets: {args.test_episodes} other episodes per team size. Arena half width "
        + ", ".join(f"{n} agents {arena_half_width(n):.2f}" for n in args.teams) + " (the paper's density).",
        f"- Columns: MSE of the next centre distance over every ordered pair; share within {args.tol}; over "
        f"pairs closer than margin + 0.1 = {args.margin + 0.1:.2f}: RMSE and the 99th percentile of the "
        "over-estimate (predicted minus true distance, the unsafe direction).",
        "",
        "| agents | model | MSE | within | near-margin RMSE | near-margin over-estimate p99 | near pairs | fit time |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['n_agents']} | {r['model']} | {r['mse']:.3e} | {r['within']:.3f} | {r['near_rmse']:.4f} "
                     f"| {r['near_over_p99']:.4f} | {r['near_pairs']} | {r['fit_s']:.0f} s |")
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
