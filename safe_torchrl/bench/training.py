"""End-to-end cost of safety: ``python -m safe_torchrl.bench.training [--reps 3] [--episodes 500] [--cases ...] [--write]``.

Short trainings of ``experiment=default`` (``--episodes`` episodes: 5 iterations of 100 by
default; no periodic tests, so ``train_s`` is collection and updates only) for ``safety=none``, ``hard`` and ``soft``, in the
three case studies (nominal, UI, ED) or the VMAS tasks (``--cases give_way,passage,simple_spread``),
each a fresh ``train.py`` process with one torch thread.
The variants are interleaved (none, hard, soft, then hard, soft, none, ...), so a change in the
machine's load hits them alike; each cell is the median ``timing.train_s`` (training only: the
constraint-model fit is in ``setup_s``) over ``--reps`` repetitions, with its range.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from safe_torchrl.bench.projection import publish

ROOT = Path(__file__).resolve().parents[2]
CASES = {"nominal": [], "UI": ["env.init=unsafe", "safety.margin=0.35"], "ED": ["env.disturbance=1.0"],
         "give_way": ["env=give_way"], "passage": ["env=passage"], "simple_spread": ["env=simple_spread"]}
CASE_STUDIES = ("nominal", "UI", "ED")
VARIANTS = ("none", "hard", "soft")


def train_seconds(out: Path, case: str, variant: str, episodes: int, seed: int, cache: Path, root: Path = ROOT) -> float:
    """``timing.train_s`` of one short training run in its own process (``root``: the checkout whose
    ``train.py`` runs, e.g. an older commit's worktree for a before/after)."""
    run_dir = out / f"{case}_{variant}_{len(list(out.iterdir()))}"
    command = [sys.executable, str(root / "train.py"), f"safety={variant}", f"episodes={episodes}", f"seed={seed}",
               "progress=false", "threads=1", "test_episodes=20",
               "test_every=0", f"hydra.run.dir={run_dir}", *CASES[case]]
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(cache)}
    subprocess.run(command, check=True, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return json.loads((run_dir / "metrics.json").read_text())["timing"]["train_s"]


def training_time(args) -> tuple[str, str]:
    roots = [Path(r) for r in (args.root or [str(ROOT)])]
    cases = args.cases
    seconds = {(root, case, v): [] for root in roots for case in cases for v in VARIANTS}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "runs"
        out.mkdir()
        for rep in range(args.reps):
            for case in cases:
                order = VARIANTS[rep % 3:] + VARIANTS[:rep % 3]
                for variant in order:
                    for number, root in enumerate(roots):
                        cache = Path(args.cache) if args.cache else Path(tmp) / f"models{number}"
                        t = train_seconds(out, case, variant, args.episodes, args.seed, cache, root)
                        seconds[root, case, variant].append(t)
                        print(f"  rep {rep + 1} {root.name} {case} {variant}: train_s {t:.1f}", file=sys.stderr,
                              flush=True)
    med = {k: statistics.median(v) for k, v in seconds.items()}
    cell = lambda k: f"{med[k]:.1f} ({min(seconds[k]):.1f}-{max(seconds[k]):.1f})"  # noqa: E731
    lines = [
        f"Command: `python -m safe_torchrl.bench.training --reps {args.reps} --episodes {args.episodes}"
        + "".join(f" --root {r}" for r in (args.root or []))
        + ("" if tuple(cases) == CASE_STUDIES else f" --cases {','.join(cases)}") + (" --write" if args.write else "")
        + f"`; load average before the run {args.load:.1f} on {os.cpu_count()} cores.  ",
        f"`experiment=default` with `episodes={args.episodes}` ({args.episodes // 100} iterations of the task's "
        "horizon), "
        f"`seed={args.seed}`, `threads=1`, `test_every=0`, `test_episodes=20`; each run a fresh `train.py`; variants (and "
        "checkouts) interleaved. Cells: median `train_s` in seconds (range) over the repetitions; ratios of medians.",
        "",
        "| checkout | case | none s | hard s | hard / none | soft s | soft / none |",
        "|---|---|---|---|---|---|---|",
    ]
    for root in roots:
        for case in cases:
            none = med[root, case, "none"]
            lines.append(f"| {root.name} | {case} | {cell((root, case, 'none'))} | {cell((root, case, 'hard'))} | "
                         f"{med[root, case, 'hard'] / none:.2f}x | {cell((root, case, 'soft'))} | "
                         f"{med[root, case, 'soft'] / none:.2f}x |")
    title = "Training time, end to end" + ("" if tuple(cases) == CASE_STUDIES else " on the VMAS tasks")
    return title, "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3, help="repetitions of each (case, variant)")
    parser.add_argument("--episodes", type=int, default=500, help="episodes per run (100 per iteration)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", help="constraint-model cache directory (default: a fresh temporary one)")
    parser.add_argument("--root", action="append", help="a checkout whose train.py runs (repeat it to compare "
                        "checkouts, interleaved; default: this one)")
    parser.add_argument("--cases", type=lambda s: s.split(","), default=list(CASE_STUDIES),
                        help=f"comma-separated cases of {', '.join(CASES)} (default: the three case studies)")
    parser.add_argument("--write", action="store_true", help="also write the section into docs/BENCHMARKS.md")
    args = parser.parse_args(argv)
    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        parser.error(f"--cases: unknown {unknown}; choose from {', '.join(CASES)}")
    args.load = os.getloadavg()[0]
    publish(*training_time(args), args.write)


if __name__ == "__main__":
    main()
