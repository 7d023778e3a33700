"""docs/RESULTS.md's "Algorithms" table: the columns that compare learners, from run directories.

    python docs/algorithms_table.py docs/runs/issue26/ui docs/runs/issue26/ui_ppo ... > table.md

Per group (case, method, commit): training reward, new collisions in training and test, the share of
unconstrained new training collisions, training time and its ratio to the same learner's
unconstrained group, and for the Lagrangian baseline the final multiplier and episode cost. Each
cell is the mean over seeds with its 95% t-interval, as ``safe_torchrl.report`` computes them.
"""
from __future__ import annotations

import statistics
import sys
from pathlib import Path

from safe_torchrl.report import STRATEGY_ORDER, _mean, _values, baseline, collect, mean_ci, method_name

ORDER = ["MADDPG", "IDDPG", "MAPPO", "IPPO", "MASAC"]


def _last(group, key: str) -> list[float]:
    return [run["iterations"][-1][key] for run in group.runs if key in run["iterations"][-1]]


def _commit(group) -> str:
    return str((group.runs[0].get("code") or {}).get("commit") or "")[:7]


def table(roots: list[Path]) -> str:
    collection = collect(roots)
    lines = ["| case | method | commit | seeds | reward (training) | new collisions, training | share of unconstrained | "
             "new collisions, test | reward (test) | train_s | vs unconstrained | lambda, cost (last iteration) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def order(group):
        learner = method_name(group.config).split()[-1]
        return (group.case, ORDER.index(learner) if learner in ORDER else 99, _commit(group),
                STRATEGY_ORDER.get(group.strategy, 9))

    for group in sorted(collection.groups, key=order):
        base = baseline(collection, group)
        new, base_new = _mean(group, "train/collisions_new"), _mean(base, "train/collisions_new") if base else None
        time, base_time = _mean(group, "timing.train_s"), _mean(base, "timing.train_s") if base else None
        lam, cost = _last(group, "train/lagrangian/lambda"), _last(group, "train/lagrangian/cost")
        cells = [group.case, method_name(group.config), f"`{_commit(group)}`", str(len(group.seeds)),
                 mean_ci(_values(group, "train/reward_mean")),
                 mean_ci(_values(group, "train/collisions_new"), 0.0),
                 f"{new / base_new:.3%}" if base_new else "-",
                 mean_ci(_values(group, "test/collisions_new"), 0.0),
                 mean_ci(_values(group, "test/reward_mean")),
                 f"{time:.0f}", f"{time / base_time:.2f}x" if base_time else "-",
                 f"{statistics.fmean(lam):.2f}, {statistics.fmean(cost):.2f}" if lam else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(table([Path(p) for p in sys.argv[1:]]))
