"""PNG plots of a run: episode reward and cumulative collisions over training."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_training(history: list[dict], run_dir: str | Path) -> None:
    run_dir = Path(run_dir)
    episodes = [row["train/episodes_cumulative"] for row in history]
    for name, key, ylabel in (("reward.png", "train/reward_mean", "mean episode reward"),
                              ("collisions.png", "train/collisions_cumulative", "cumulative collisions")):
        rows = [(e, row[key]) for e, row in zip(episodes, history) if key in row]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot([e for e, _ in rows], [v for _, v in rows], label="training")
        tests = [(e, row["test/reward_mean"]) for e, row in zip(episodes, history) if "test/reward_mean" in row]
        if key == "train/reward_mean" and tests:  # the periodic test (no noise, layer on)
            ax.plot([e for e, _ in tests], [v for _, v in tests], "o--", label="periodic test")
            ax.legend()
        ax.set_xlabel("training episodes")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(run_dir / name, dpi=100)
        plt.close(fig)
