"""The solver on problems a real run asked it: ``python -m safe_torchrl.bench.recorded [--cases ...] [--write]``.

Synthetic families (:mod:`.projection`) have rows we designed; a training run has its own:
give_way's octagon and wall rows, passage's box corners, a goal-seeking team's contacts. This
bench records every backend call of a short training run per case (``train.py``'s trainer in
this process, the layer's solver wrapped), with exploration noise and the policy as it learns,
then replays the recorded problems through the solver with each set of options, side by side in
one process, one torch thread, the variants interleaved over ``--reps`` passes (best pass per
variant). It checks that every variant returns the same actions and statuses as the default,
and reports the milliseconds per call, per instance, and where the instances ended.

Variants (:class:`~safe_torchrl.safety.solvers.options.SolverOptions` fields): the default;
``many_rows_give_up_after`` unbounded ("no give-up"); ``stuck_row_tol=0`` ("no release" of the
coordinates a stuck row rests on); ``many_rows_rounds=False`` ("before": above ``few_rows`` rows
straight to the interior point, as the solver was before the many-row rounds). With
``--variants no_sync``: the path off the CPU (CUDA's), forced with ``cascade_devices=()``, with
and without ``no_sync_exit_reads``, beside the CPU's cascade.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from safe_torchrl.bench.projection import publish

TITLE = "The solver on recorded problems"
ROOT = Path(__file__).resolve().parents[2]
CASES = {"give_way": ["env=give_way"], "passage": ["env=passage"], "simple_spread": ["env=simple_spread"],
         "navigation_unsafe": ["env.init=unsafe", "safety.margin=0.35"]}
VARIANTS = {"default": {}, "no give-up": {"many_rows_give_up_after": 10 ** 6}, "no release": {"stuck_row_tol": 0.0},
            "before": {"many_rows_rounds": False}}
# The path off the CPU (CUDA), forced here with cascade_devices=(): its fixed schedule, and the same
# with a host read after each stage that stops it once every instance has finished.
NO_SYNC_TITLE = "The no-sync path's early exit"
NO_SYNC_VARIANTS = {"cascade (CPU path)": {}, "fixed schedule": {"cascade_devices": ()},
                    "fixed + exit reads": {"cascade_devices": (), "no_sync_exit_reads": True}}
SETS = {"rows": (TITLE, VARIANTS, "default"), "no_sync": (NO_SYNC_TITLE, NO_SYNC_VARIANTS, "fixed schedule")}


def record_calls(case: str, safety: str, episodes: int, seed: int, cache: Path, out: Path,
                 extra: tuple[str, ...] = ()) -> list[dict]:
    """Every call of the batched backend (its inputs, detached) in a ``train.py`` run of ``episodes``
    episodes (``experiment=default``, no periodic test; ``extra``: more overrides), in this process."""
    from hydra import compose, initialize_config_dir

    from safe_torchrl.config import register_configs, validate
    from safe_torchrl.safety.solvers import batched
    from safe_torchrl.trainer import train

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"safety={safety}", f"episodes={episodes}", f"seed={seed}",
                                                       "threads=1", "progress=false", "test_every=0",
                                                       "test_episodes=4", *CASES[case], *extra])
    cfg.safety.model.cache_dir = str(cache)
    validate(cfg)
    calls, solve = [], batched.solve

    def recording(action, G, h, *, soft, rho, low, high, options=None):
        if action.shape[0] and not torch.is_grad_enabled():
            calls.append({"action": action.detach().clone(), "G": G.detach().clone(), "h": h.detach().clone(),
                          "soft": soft, "rho": rho, "low": None if low is None else low.detach().clone(),
                          "high": None if high is None else high.detach().clone()})
        return solve(action, G, h, soft=soft, rho=rho, low=low, high=high, options=options)

    batched.solve = recording
    try:
        train(cfg, out)
    finally:
        batched.solve = solve
    return calls


def replay(calls: list[dict], options) -> tuple[float, list, torch.Tensor]:
    """Seconds for all ``calls`` with ``options``, the answers, and the count per status."""
    from safe_torchrl.safety.solvers import batched

    answers, counts, seconds = [], torch.zeros(8, dtype=torch.long), 0.0
    for c in calls:
        start = time.perf_counter()
        p = batched.solve(c["action"], c["G"], c["h"], soft=c["soft"], rho=c["rho"], low=c["low"], high=c["high"],
                          options=options)
        seconds += time.perf_counter() - start
        answers.append((p.action, p.status))
        counts += torch.bincount(p.status.long(), minlength=8)[:8]
    return seconds, answers, counts


def stage_ends(calls: list[dict]) -> tuple[int, int]:
    """(instances, of them finished in the few-row rounds) under the default options."""
    from safe_torchrl.safety.solvers import batched, cascade

    ended, stage = [0], cascade.few_rows_stage

    def counting(prob, **kwargs):
        p = stage(prob, **kwargs)
        ended[0] += int(p.ok.sum())
        return p

    cascade.few_rows_stage = counting
    try:
        for c in calls:
            batched.solve(c["action"], c["G"], c["h"], soft=c["soft"], rho=c["rho"], low=c["low"], high=c["high"])
    finally:
        cascade.few_rows_stage = stage
    return sum(c["action"].shape[0] for c in calls), ended[0]


def recorded_problems(args) -> tuple[str, str]:
    from safe_torchrl.safety.solvers.options import SolverOptions
    from safe_torchrl.safety.solvers.result import Status

    torch.set_num_threads(1)
    title, variants, reference = SETS[args.variants]
    lines = [
        f"Command: `python -m safe_torchrl.bench.recorded --cases {','.join(args.cases)} --episodes {args.episodes} "
        f"--reps {args.reps}{f' --variants {args.variants}' if args.variants != 'rows' else ''}"
        f"{' --write' if args.write else ''}`; one torch thread, on {os.cpu_count()} cores.  ",
        f"Each case: every solver call of a `train.py` run (`experiment=default episodes={args.episodes} "
        f"seed={args.seed}`, MADDPG with OU noise before the layer), recorded, then replayed with each option set, "
        "interleaved, best of the passes. Cells: ms per call (us per instance). `same` = every action and status "
        f"of every variant equal to {reference!r}'s" + (" (the cascade's are not compared: another path, its answers "
                                                       "agree to the solver's tolerances)." if args.variants == "no_sync"
                                                       else "."),
        "",
        "| case | layer | calls | instances, K x n | ended in the few-row rounds | " + " | ".join(variants)
        + " | same |",
        "|---|---|---|---|---|" + "---|" * len(variants) + "---|",
    ]
    compared = [name for name in variants if args.variants != "no_sync" or name != "cascade (CPU path)"]
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            for safety in ("hard", "soft"):
                calls = record_calls(case, safety, args.episodes, args.seed, Path(args.cache or Path(tmp) / "models"),
                                     Path(tmp) / f"{case}_{safety}")
                options = {name: dataclasses.replace(SolverOptions(), **kw) for name, kw in variants.items()}
                best = {name: float("inf") for name in variants}
                answers, counts = {}, {}
                for _ in range(args.reps):
                    for name, opt in options.items():
                        seconds, answers[name], counts[name] = replay(calls, opt)
                        best[name] = min(best[name], seconds)
                    times = ", ".join(f"{k} {v * 1e3 / len(calls):.2f} ms" for k, v in best.items())
                    print(f"  {case} {safety}: {times}", file=sys.stderr, flush=True)
                same = all(torch.equal(a, b) and torch.equal(s, t) for name in compared
                           for (a, s), (b, t) in zip(answers[name], answers[reference]))
                total, ended = stage_ends(calls)
                solved = int(counts[reference][int(Status.SOLVED)])
                shapes = sorted({tuple(c["G"].shape[1:]) for c in calls})
                cells = " | ".join(f"{best[name] * 1e3 / len(calls):.2f} ({best[name] * 1e6 / total:.0f})"
                                   for name in variants)
                lines.append(f"| {case} | {safety} | {len(calls)} | {total} ({solved} solved), "
                             f"{', '.join(f'{k} x {n}' for k, n in shapes)} | {ended / total:.1%} | {cells} | "
                             f"{'yes' if same else 'NO'} |")
    return title, "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=lambda s: s.split(","), default=list(CASES),
                        help=f"comma-separated, from {','.join(CASES)}")
    parser.add_argument("--episodes", type=int, default=200, help="episodes of each recorded run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reps", type=int, default=3, help="replay passes per variant (best is kept)")
    parser.add_argument("--cache", help="constraint-model cache (default: a fresh one, fitted here)")
    parser.add_argument("--variants", choices=sorted(SETS), default="rows",
                        help="rows: the many-row rounds' options; no_sync: the CUDA path's fixed schedule, forced "
                             "on this device, with and without its exit reads")
    parser.add_argument("--write", action="store_true", help="replace the set's '## <title>' in docs/BENCHMARKS.md")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.cases) - set(CASES))
    if unknown:
        parser.error(f"--cases: unknown {unknown}; choose from {','.join(CASES)}")
    publish(*recorded_problems(args), args.write)


if __name__ == "__main__":
    main()
