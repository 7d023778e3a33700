"""docs/RESULTS.md's "Tasks" table: per task and method, reward, new collisions of every kind, the
infeasible share and training time against the unconstrained group, from run directories.

    python docs/tasks_table.py multirun/issue25/give_way multirun/issue25/passage ... > table.md

Each cell is the mean over seeds with its 95% t-interval, as ``safe_torchrl.report`` computes them;
a kind the task has no bodies for is ``-``.
"""
from __future__ import annotations

import sys
from pathlib import Path

from safe_torchrl.report import STRATEGY_ORDER, _mean, _values, baseline, collect, mean_ci, method_name

KINDS = ("agent_agent", "agent_obstacle", "arena")


def _cell(group, key: str, floor=None) -> str:
    values = _values(group, key)
    return mean_ci(values, floor) if values else "-"


def table(roots: list[Path]) -> str:
    collection = collect(roots)
    header = ["task", "method", "seeds", "reward (training)", "reward (test)"]
    for kind in KINDS:
        header += [f"new {kind}, training", f"new {kind}, test"]
    header += ["inherited (all kinds), training", "infeasible episodes, training", "train_s", "vs unconstrained"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    groups = sorted(collection.groups, key=lambda g: (g.case, STRATEGY_ORDER.get(g.strategy, 9)))
    for group in groups:
        base = baseline(collection, group)
        time, base_time = _mean(group, "timing.train_s"), _mean(base, "timing.train_s") if base else None
        cells = [group.case, method_name(group.config), str(len(group.seeds)),
                 _cell(group, "train/reward_mean"), _cell(group, "test/reward_mean")]
        for kind in KINDS:
            cells += [_cell(group, f"train/collisions/{kind}/new", 0.0), _cell(group, f"test/collisions/{kind}/new", 0.0)]
        inherited = [sum(run.get(f"train/collisions/{kind}/inherited", 0) for kind in KINDS) for run in group.runs]
        cells += [mean_ci(inherited, 0.0), _cell(group, "train/infeasible_episode_fraction", 0.0), f"{time:.0f}",
                  f"{time / base_time:.2f}x" if base_time else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(table([Path(p) for p in sys.argv[1:]]))
