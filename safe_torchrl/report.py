"""Collect the metrics.json files of finished runs into the paper's Table 1 shape.

    python -m safe_torchrl.report multirun/results [more dirs or run dirs] [--out table.md] [--plots figures/]

Runs are pooled only when they differ in nothing but the seed: every config
setting (except the purely operational ``progress``, ``logger``, ``threads`` and
the cache location) and the code commit must match, otherwise they form separate
groups. The report lists the groups it made (with the settings that tell them
apart), counts distinct seeds, and names every failed run it skipped and every
path that held no run. Each cell is the mean over seeds with a 95% confidence
interval mean +- sem * t(0.975, n-1), as in the paper.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

from safe_torchrl.atomic import atomic_write, check_writable
from safe_torchrl.config import flatten
from safe_torchrl.plots import count_axis, moving_average

# t(0.975, dof) for dof 1..30; beyond that the normal quantile.
_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042]
COLUMNS = [("train/reward_mean", "reward (training)"), ("train/collisions_total", "collisions, training"),
           ("train/collisions_new", "new collisions, training"), ("test/collisions_total", "collisions, test"),
           ("test/collisions_new", "new collisions, test"),
           ("train/infeasible_episode_fraction", "infeasible episodes, training"),
           ("train/intervention_rate", "intervention rate, training"),
           ("train/intervention_mean", "mean intervention, training"),
           ("test/reward_mean", "reward (test)"), ("wall_time_s", "wall time (s)"),
           ("timing.train_s", "training time (s)")]
STRATEGY_ORDER = {"none": 0, "hard": 1, "soft": 2, "lagrangian": 3}


def method_name(config: dict) -> str:
    """e.g. "soft MADDPG", "IDDPG" (unconstrained), from a run's config."""
    from safe_torchrl.algorithms import display_name

    algo = (config.get("algo") or {}).get("name", "maddpg")
    strategy = config["safety"]["strategy"]
    learner = display_name(algo)
    return learner if strategy == "none" else f"{strategy} {learner}"
# Ratios of a group's mean to its unconstrained baseline's mean of the same metric.
RATIOS = [("train/collisions_total", "collisions, training, vs unconstrained"),
          ("train/collisions_new", "new collisions, training, vs unconstrained"),
          ("test/collisions_new", "new collisions, test, vs unconstrained")]
# Settings that do not change what a run computes; every other one separates groups.
OPERATIONAL = {"seed", "progress", "logger", "threads", "safety.model.cache_dir", "safety.model.lock_timeout_s",
               "resume", "checkpoint_every", "test_every", "test_episodes_periodic"}


def case_study(config: dict) -> str:
    """The task and case study: ``UI``, ``ED(d=1)``, ``nominal`` on navigation; the scenario's name,
    e.g. ``give_way``, on a VMAS task."""
    env = config["env"]
    if env.get("task", "navigation") != "navigation":
        return str(env.get("scenario")).rpartition(":")[2].rpartition("/")[2]
    parts = []
    if env["init"] == "unsafe":
        parts.append("UI")
    if env["disturbance"] > 0:
        parts.append(f"ED(d={env['disturbance']:g})")
    return "+".join(parts) or "nominal"


def _t975(dof: int) -> float:
    return _T975[dof - 1] if dof <= len(_T975) else 1.96


def mean_ci(values: list[float], floor: float | None = None) -> str:
    """``mean (low, high)``: the mean and its 95% t-interval; ``floor`` clips the interval
    (0 for counts and shares, which cannot be negative)."""
    m = statistics.fmean(values)
    if len(values) < 2:
        return f"{m:.4g}"
    half = _t975(len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values))
    low = m - half if floor is None else max(floor, m - half)
    return f"{m:.4g} ({low:.4g}, {m + half:.4g})"


def is_count(key: str) -> bool:
    """Metrics that cannot be negative (counts, shares, rates, times)."""
    return not key.endswith("reward_mean")


def settings(metrics: dict, same_code: tuple[str, ...] = ()) -> dict[str, str]:
    """What identifies a run's meaning: its config without the seed and operational keys, and its
    commit. A commit among ``same_code`` (hashes or their prefixes, which the caller has checked
    compute the same numbers) counts as one, and its config gets the schema's defaults for keys
    added since (as a resume reads it)."""
    from safe_torchrl.resume import with_defaults

    config, commit = metrics["config"], (metrics.get("code") or {}).get("commit")
    if commit and any(commit.startswith(c) for c in same_code):
        config, commit = with_defaults(config), "+".join(same_code)
    flat = {k: json.dumps(v) for k, v in flatten(config).items() if k not in OPERATIONAL}
    flat["code.commit"] = json.dumps(commit)
    return flat


@dataclass
class Group:
    """Runs that differ only in the seed."""

    settings: dict[str, str]
    runs: list[dict] = field(default_factory=list)
    paths: list[Path] = field(default_factory=list)
    label: str = ""  # the settings that tell this group apart from the others, filled by collect()

    @property
    def config(self) -> dict:
        return self.runs[0]["config"]

    @property
    def case(self) -> str:
        return case_study(self.config)

    @property
    def strategy(self) -> str:
        return self.config["safety"]["strategy"]

    @property
    def seeds(self) -> list[int]:
        return sorted({r["config"]["seed"] for r in self.runs})


@dataclass
class Collection:
    groups: list[Group]
    skipped: list[str]  # failed or unreadable runs, and paths without any run, with the reason


def _metrics_files(root: Path) -> list[Path]:
    if root.is_file() and root.name == "metrics.json":
        return [root]
    return sorted(root.rglob("metrics.json")) if root.is_dir() else []


def collect(roots: list[Path] | Path, same_code: tuple[str, ...] = ()) -> Collection:
    """Every run under ``roots``, grouped by all settings but the seed (``same_code``: see :func:`settings`)."""
    roots = [roots] if isinstance(roots, Path) else list(roots)
    by_key: dict[tuple, Group] = {}
    skipped: list[str] = []
    for root in roots:
        files = _metrics_files(Path(root))
        if not files:
            skipped.append(f"{root}: no metrics.json found")
        for path in files:
            try:
                metrics = json.loads(path.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
                skipped.append(f"{path}: unreadable ({type(error).__name__}: {error})")
                continue
            reason = unusable(metrics)
            if reason is not None:
                skipped.append(f"{path}: {reason}")
                continue
            if metrics.get("status") != "completed":
                skipped.append(f"{path}: status {metrics.get('status')!r} ({metrics.get('error', 'no error recorded')})")
                continue
            try:
                s = settings(metrics, same_code)
                case_study(metrics["config"])  # reads config.env: a malformed one is skipped here, not mid-report
            except (KeyError, TypeError, ValueError, AttributeError) as error:
                skipped.append(f"{path}: malformed config ({type(error).__name__}: {error})")
                continue
            group = by_key.setdefault(tuple(sorted(s.items())), Group(s))
            group.runs.append(metrics)
            group.paths.append(path.parent)
    groups = sorted(by_key.values(), key=lambda g: (g.case, STRATEGY_ORDER.get(g.strategy, 9)))
    _label(groups)
    return Collection(groups, skipped)


def unusable(metrics) -> str | None:
    """Why a parsed metrics.json cannot be reported (None: it can): not an object, no config
    or strategy, or a reported metric that is not a finite number."""
    if not isinstance(metrics, dict):
        return f"not a run's metrics (a JSON {type(metrics).__name__})"
    if metrics.get("status") != "completed":
        return None  # reported with its status by the caller
    config = metrics.get("config")
    if not isinstance(config, dict) or not isinstance(config.get("safety"), dict) or "strategy" not in config["safety"]:
        return "no config with safety.strategy: not a run's metrics"
    if not isinstance(config.get("env"), dict):
        return "no config.env: not a run's metrics"
    seed = config.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        return f"config.seed={seed!r} is not an integer"
    history = metrics.get("iterations")
    if not isinstance(history, list) or not all(isinstance(row, dict) for row in history):
        return "no per-iteration record (iterations): not a complete run's metrics"
    for key in ["train/episodes", *(k for k, _ in COLUMNS)]:
        value = metrics.get(key, 0)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return f"{key}={value!r} is not a finite number"
    return None


def _label(groups: list[Group]) -> None:
    """Label each group by the settings that differ between groups of the same case and method
    (strategy and learner: the method's name already tells learners apart)."""
    for group in groups:
        peers = [g for g in groups if (g.case, method_name(g.config)) == (group.case, method_name(group.config))]
        keys = sorted({k for g in peers for k in set(g.settings) | set(group.settings)
                       if g.settings.get(k) != group.settings.get(k)})
        group.label = ", ".join(f"{k}={json.loads(group.settings[k]) if k in group.settings else '-'}"
                                for k in keys)


def baseline(collection: Collection, group: Group) -> Group | None:
    """The unconstrained group run with the same settings outside ``safety.*`` (same case,
    schedule, algorithm and commit), if there is one."""
    def outside_safety(g: Group) -> dict:
        return {k: v for k, v in g.settings.items() if not k.startswith("safety.")}

    for other in collection.groups:
        if other.strategy == "none" and outside_safety(other) == outside_safety(group):
            return other
    return None


_MISSING = object()


def value(run: dict, key: str):
    """A metric of a run: a top-level key (``train/reward_mean``) or a dotted path into a
    nested entry (``timing.train_s``); ``_MISSING`` when the run has none."""
    if key in run:
        return run[key]
    node = run
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def _values(group: Group, key: str) -> list[float]:
    return [v for v in (value(r, key) for r in group.runs) if v is not _MISSING]


def _mean(group: Group, key: str) -> float | None:
    values = _values(group, key)
    return statistics.fmean(values) if values else None


# Per constraint kind beyond agent-agent (whose counts are the columns above): new collisions in
# training and test, and the inherited ones in training.
KIND_COLUMNS = [("train/collisions/{kind}/new", "new {kind} collisions, training"),
                ("test/collisions/{kind}/new", "new {kind} collisions, test"),
                ("train/collisions/{kind}/inherited", "inherited {kind} collisions, training")]
STATIC_KINDS = ("agent_obstacle", "arena")


def kind_columns(collection: Collection) -> list[tuple[str, str]]:
    """The per-kind columns of the kinds some run counted."""
    return [(key.format(kind=kind), name.format(kind=kind)) for kind in STATIC_KINDS for key, name in KIND_COLUMNS
            if any(_values(g, key.format(kind=kind)) for g in collection.groups)]


def table(collection: Collection) -> str:
    """The results table: mean (95% CI) over seeds per group, plus collisions (all, and new
    ones in training and test) and time (training time where the runs record it, else wall
    time) relative to the matching unconstrained group (ratio of the means). A column no run
    has (e.g. the collision split, in runs from before it existed) is left out."""
    columns = [(key, name) for key, name in COLUMNS if any(_values(g, key) for g in collection.groups)]
    columns[5:5] = kind_columns(collection)  # after the agent-agent collision columns
    present = {key for key, _ in columns}
    time_key = "timing.train_s" if "timing.train_s" in present else "wall_time_s"
    kind_ratios = [(key, f"{name} vs unconstrained") for key, name in kind_columns(collection) if "/new" in key]
    ratios = [(key, name, "{:.2%}") for key, name in RATIOS + kind_ratios if key in present] + [
        (time_key, "time vs unconstrained", "{:.2f}x")]
    names = [name for _, name in columns] + [name for _, name, _ in ratios]
    header = "| case | method | settings | seeds | episodes | " + " | ".join(names) + " |"
    lines = [header, "|" + "---|" * (5 + len(names))]
    for group in collection.groups:
        cells = [mean_ci(_values(group, key), 0.0 if is_count(key) else None) if _values(group, key) else "-"
                 for key, _ in columns]
        base = baseline(collection, group)
        for key, _, fmt in ratios:
            num, den = _mean(group, key), _mean(base, key) if base else None
            cells.append(fmt.format(num / den) if num is not None and den else "-")
        method = method_name(group.config)
        seeds = f"{len(group.seeds)}{'*' if len(group.seeds) < 3 else ''}"
        lines.append(f"| {group.case} | {method} | {group.label or '-'} | {seeds} | "
                     f"{group.runs[0]['train/episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def legend(collection: Collection) -> str:
    """What the table's cells are, for the top of a table file."""
    few = [g for g in collection.groups if len(g.seeds) < 3]
    lines = ["Each cell: the mean over the group's seeds (column `seeds`), then its 95% t-interval "
             "(mean +- t(0.975, n-1) * sd / sqrt(n), clipped at 0 for counts, shares and times) in "
             "parentheses; one seed: the value alone. Collisions "
             "are pair-steps (a colliding pair counted at every step it overlaps), summed over the phase's "
             "episodes. The `vs unconstrained` columns are ratios of means against the unconstrained group with "
             "the same settings and learner (safety=none)."]
    if few:
        lines.append(f"**Fewer than 3 seeds** in {len(few)} group(s) (marked `*` in `seeds`): their intervals are "
                     "too wide to read, or absent.")
    return "\n".join(lines)


def describe(collection: Collection) -> str:
    """Which groups were made (runs, distinct seeds, directories), and what was skipped."""
    lines = [f"{len(collection.groups)} group(s):"]
    for group in collection.groups:
        seeds = group.seeds
        dup = f", {len(group.runs) - len(seeds)} duplicate seed run(s)" if len(group.runs) > len(seeds) else ""
        lines.append(f"- {group.case} / {method_name(group.config)}"
                     f"{' [' + group.label + ']' if group.label else ''}: {len(group.runs)} run(s), "
                     f"{len(seeds)} distinct seed(s) {seeds}{dup}; "
                     f"commit {json.loads(group.settings['code.commit'])}")
    if collection.skipped:
        lines.append(f"skipped {len(collection.skipped)}:")
        lines.extend(f"- {reason}" for reason in collection.skipped)
    return "\n".join(lines)


def plot_cases(collection: Collection, out_dir: Path, window: int = 3) -> list[Path]:
    """Per case study: mean episode reward (moving average over ``window`` iterations) and
    cumulative collisions over training, one line per group, mean over seeds with its 95%
    t-interval as a band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for case in sorted({g.case for g in collection.groups}):
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        top: dict = {}
        for group in [g for g in collection.groups if g.case == case]:
            histories = [r["iterations"] for r in group.runs]
            length = min(len(h) for h in histories)
            episodes = [row["train/episodes_cumulative"] for row in histories[0][:length]]
            name = method_name(group.config) + (f" [{group.label}]" if group.label else "")
            for ax, key, smooth in zip(axes, ("train/reward_mean", "train/collisions_cumulative"), (True, False)):
                series = [[h[i].get(key, float("nan")) for i in range(length)] for h in histories]
                if smooth:
                    series = [moving_average(s, window) for s in series]
                mean = [statistics.fmean(col) for col in zip(*series)]
                seeds = len(group.seeds)
                line, = ax.plot(episodes, mean, label=f"{name} ({seeds} seed{'s' if seeds > 1 else ''})")
                if len(series) > 1:  # 95% t-interval of the mean over seeds (counts: clipped at 0)
                    half = [_t975(len(series) - 1) * statistics.stdev(col) / math.sqrt(len(series))
                            for col in zip(*series)]
                    low = [m - h if smooth else max(0.0, m - h) for m, h in zip(mean, half)]
                    ax.fill_between(episodes, low, [m + h for m, h in zip(mean, half)],
                                    color=line.get_color(), alpha=0.2)
                    top[ax] = max(top.get(ax, 0.0), max(m + h for m, h in zip(mean, half)))
                else:
                    top[ax] = max(top.get(ax, 0.0), max(mean, default=0.0))
        for ax, label in zip(axes, (f"mean episode reward (moving average, {window} iterations)",
                                    "collision pair-steps so far (cumulative)")):
            ax.set_xlabel("training episodes")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        count_axis(axes[1], top.get(axes[1], 0.0))
        several = any(len(g.seeds) > 1 for g in collection.groups if g.case == case)
        fig.suptitle(f"{case}: mean over seeds, band = 95% interval of the mean" if several else f"{case}: one seed")
        handles, labels = axes[0].get_legend_handles_labels()  # one legend for both, below them
        columns = 2 if max(map(len, labels), default=0) <= 60 else 1
        labels = [textwrap.fill(label, 150 // columns) for label in labels]
        rows = sum(label.count("\n") + 1 for label in labels[::columns]) if columns == 1 else math.ceil(
            len(labels) / 2)
        fig.set_size_inches(11, 4 + 0.22 * rows)
        fig.legend(handles, labels, loc="lower center", ncol=columns, fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, 0.22 * rows / (4 + 0.22 * rows) + 0.01, 1, 1))
        slug = case.replace("(", "_").replace(")", "").replace("=", "").replace("+", "_").replace(" ", "_")
        path = out_dir / f"training_{slug}.png"
        atomic_write(path, lambda f, fig=fig: fig.savefig(f, format="png", dpi=100))
        plt.close(fig)
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", type=Path, help="run directories, or directories holding them")
    parser.add_argument("--out", type=Path, help="also write the table to this markdown file")
    parser.add_argument("--plots", type=Path, help="also write per-case training plots into this folder")
    args = parser.parse_args(argv)
    try:  # before reading any run: the outputs can be written
        if args.out:
            check_writable(args.out)
        if args.plots:
            check_writable(args.plots, directory=True)
    except OSError as error:
        raise SystemExit(f"error: {error}") from None
    collection = collect(args.roots)
    print(describe(collection), file=sys.stderr)
    if not collection.groups:
        raise SystemExit(f"no completed runs (metrics.json with status 'completed') under {args.roots}")
    text = table(collection)
    print(text)
    try:  # a disk that fills now: one line and exit 3 (outputs not written), as train.py does
        if args.out:
            atomic_write(args.out, lambda f: f.write(legend(collection) + "\n\n" + text + "\n"), binary=False)
        if args.plots:
            for path in plot_cases(collection, args.plots):
                print(f"wrote {path}", file=sys.stderr)
    except OSError as error:
        print(f"error: {error}; the table is printed above", file=sys.stderr)
        raise SystemExit(3) from None


if __name__ == "__main__":
    main()
