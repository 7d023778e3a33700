"""Collect the metrics.json files of finished runs into the paper's Table 1 shape.

    python -m safe_torchrl.report multirun/2026-12-13 [--out docs/RESULTS.md]

Rows are (case study, strategy); each cell is the mean over seeds with a 95%
confidence interval mean +- sem * t(0.975, n-1), as in the paper.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
from collections import defaultdict
from pathlib import Path

# t(0.975, dof) for dof 1..30; beyond that the normal quantile.
_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042]
COLUMNS = [("train/reward_mean", "reward (training)"), ("train/collisions_total", "collisions, training"),
           ("test/collisions_total", "collisions, test"),
           ("train/infeasible_episode_fraction", "infeasible episodes, training"),
           ("test/reward_mean", "reward (test)")]
STRATEGY_ORDER = {"none": 0, "hard": 1, "soft": 2}


def case_study(config: dict) -> str:
    env = config["env"]
    parts = []
    if env["init"] == "unsafe":
        parts.append("UI")
    if env["disturbance"] > 0:
        parts.append(f"ED(d={env['disturbance']:g})")
    return "+".join(parts) or "safe init"


def mean_ci(values: list[float]) -> str:
    m = statistics.fmean(values)
    if len(values) < 2:
        return f"{m:.4g}"
    dof = len(values) - 1
    t = _T975[dof - 1] if dof <= len(_T975) else 1.96
    half = t * statistics.stdev(values) / math.sqrt(len(values))
    return f"{m:.4g} ({m - half:.4g}, {m + half:.4g})"


def collect(root: Path) -> dict[tuple[str, str], list[dict]]:
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for path in sorted(root.rglob("metrics.json")):
        metrics = json.loads(path.read_text())
        if metrics.get("status") != "completed":
            continue
        config = metrics["config"]
        groups[(case_study(config), config["safety"]["strategy"])].append(metrics)
    return groups


def table(groups: dict[tuple[str, str], list[dict]]) -> str:
    header = "| case | method | seeds | episodes | " + " | ".join(name for _, name in COLUMNS) + " |"
    lines = [header, "|" + "---|" * (4 + len(COLUMNS))]
    for (case, strategy) in sorted(groups, key=lambda k: (k[0], STRATEGY_ORDER.get(k[1], 9))):
        runs = groups[(case, strategy)]
        cells = [mean_ci([r[key] for r in runs if key in r]) if any(key in r for r in runs) else "-"
                 for key, _ in COLUMNS]
        method = {"none": "MADDPG", "hard": "hard MADDPG", "soft": "soft MADDPG"}.get(strategy, strategy)
        lines.append(f"| {case} | {method} | {len(runs)} | {runs[0]['train/episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_cases(groups: dict[tuple[str, str], list[dict]], out_dir: Path) -> list[Path]:
    """Per case study: mean episode reward and cumulative collisions over training, one line per
    strategy (first seed's run; the mean over seeds when the schedules match)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for case in sorted({c for c, _ in groups}):
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for strategy in sorted({s for c, s in groups if c == case}, key=lambda s: STRATEGY_ORDER.get(s, 9)):
            runs = groups[(case, strategy)]
            histories = [r["iterations"] for r in runs]
            length = min(len(h) for h in histories)
            episodes = [row["train/episodes_cumulative"] for row in histories[0][:length]]
            for ax, key in zip(axes, ("train/reward_mean", "train/collisions_cumulative")):
                values = [statistics.fmean(h[i].get(key, float("nan")) for h in histories) for i in range(length)]
                ax.plot(episodes, values, label=f"{strategy} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
        for ax, label in zip(axes, ("mean episode reward", "cumulative collisions")):
            ax.set_xlabel("training episodes")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.legend()
        fig.suptitle(case)
        fig.tight_layout()
        path = out_dir / f"training_{case.replace('(', '_').replace(')', '').replace('=', '').replace('+', '_').replace(' ', '_')}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", type=Path, help="directories holding run directories")
    parser.add_argument("--out", type=Path, help="also write the table to this markdown file")
    parser.add_argument("--plots", type=Path, help="also write per-case training plots into this folder")
    args = parser.parse_args()
    groups: dict = defaultdict(list)
    for root in args.roots:
        for key, runs in collect(root).items():
            groups[key].extend(runs)
    if not groups:
        raise SystemExit(f"no completed runs (metrics.json with status 'completed') under {args.roots}")
    text = table(groups)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    if args.plots:
        for path in plot_cases(groups, args.plots):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
