"""PNG plots of a run: episode reward and cumulative collisions over training."""
from __future__ import annotations

import statistics
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from safe_torchrl.atomic import atomic_write  # noqa: E402


def moving_average(values: list[float], window: int) -> list[float]:
    """Trailing mean over ``window`` points (shorter at the start)."""
    return [statistics.fmean(values[max(0, i - window + 1): i + 1]) for i in range(len(values))]


def count_axis(ax, top: float) -> None:
    """A y axis of counts: from 0 (never a band below it), at least 0..1, plain tick labels
    (no offset, no scientific notation: 59906, not 5.99064x10^1 + offset)."""
    from matplotlib.ticker import MaxNLocator, ScalarFormatter

    ax.set_ylim(0, max(1.0, top) * 1.05)
    formatter = ScalarFormatter(useOffset=False)
    formatter.set_scientific(False)
    ax.yaxis.set_major_formatter(formatter)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))


PLOTS = ("reward.png", "collisions.png")


def plot_training(history: list[dict], run_dir: str | Path, title: str = "", window: int = 3,
                  names: tuple[str, ...] = PLOTS) -> None:
    """reward.png (raw per iteration, a ``window``-iteration moving average, and the periodic
    test) and collisions.png (cumulative), both titled with ``title`` (the run's identity);
    ``names``: only those."""
    run_dir = Path(run_dir)
    episodes = [row["train/episodes_cumulative"] for row in history]
    for name, key, ylabel in (("reward.png", "train/reward_mean", "mean episode reward"),
                              ("collisions.png", "train/collisions_cumulative", "collision pair-steps so far (cumulative)")):
        if name not in names:
            continue
        rows = [(e, row[key]) for e, row in zip(episodes, history) if key in row]
        x, y = [e for e, _ in rows], [v for _, v in rows]
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        if key == "train/reward_mean":
            ax.plot(x, y, color="tab:blue", alpha=0.35, lw=1, label="training, per iteration")
            ax.plot(x, moving_average(y, window), color="tab:blue", lw=2,
                    label=f"training, moving average ({window} iterations)")
            tests = [(e, row["test/reward_mean"]) for e, row in zip(episodes, history) if "test/reward_mean" in row]
            if tests:  # the periodic test (no noise, layer on)
                ax.plot([e for e, _ in tests], [v for _, v in tests], "o--", color="tab:orange",
                        label="periodic test")
            ax.legend(fontsize=8)
        else:
            ax.plot(x, y, color="tab:red", lw=2)
            count_axis(ax, max(y, default=0))
        ax.set_xlabel("training episodes")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        atomic_write(run_dir / name, lambda f, fig=fig: fig.savefig(f, format="png", dpi=100))
        plt.close(fig)
