"""The paper's Table 1 shape from paper-scale runs, beside the paper's values.

    python docs/table1.py [--same-code A,B] <run dirs or sweep dirs>... > table.md

One row per case and method: training reward (mean over seeds, 95% t-interval), training
collision pair-steps (and as a share of the unconstrained row), test collision pair-steps per
100 episodes, infeasible training episodes, new collisions (training, test), training time per
run, and the paper's values (its reward with its 95% interval) with whether our mean reward lies
inside that interval. A case whose goals were placed apart (``env.goal_separation``, the authors'
scenario: 0.51) is its own row group. "the authors' code" rows are ``safety=paper_*`` (the paper's rows: no drift
term, no robust tightening; an infeasible QP executes the raw action; the noise before the
layer, paper_soft without the action box); "Algorithm 1's text" the same rows with
``algo.noise=after_layer``; "ours" are ``safety=hard|soft``. Runs of different commits pool only
when ``--same-code`` names them (commits checked to compute the same numbers); a group told apart
from its method's other groups by a setting is labelled with it.
"""
import json
import statistics
import sys
from pathlib import Path

from safe_torchrl.report import collect, mean_ci

# The paper's Table 1 (10 seeds, 8000 episodes), docs/PAPER.md: reward and its 95% interval, training and
# test collisions, hard-QP infeasible episodes.
PAPER = {("UI", "none"): (-94.47, (-108.09, -80.84), 174267, 1386.5, None),
         ("UI", "hard"): (-84.13, (-95.04, -73.22), 27210, 137.4, 0.209),
         ("UI", "soft"): (-136.39, (-146.79, -125.99), 3977, 52.8, None),
         ("ED(d=1)", "none"): (-91.97, (-103.55, -80.39), 194844, 1499.8, None),
         ("ED(d=1)", "hard"): (-89.74, (-94.53, -84.94), 112190, 678.1, 0.567),
         ("ED(d=1)", "soft"): (-86.54, (-94.22, -78.86), 3899, 40.8, None)}
AUTHORS = "the authors' code"
TEXT = "Algorithm 1's text"  # the paper's rows with the noise after the layer (algo.noise=after_layer)
ORDER = ["MADDPG", f"hard, {AUTHORS}", f"soft, {AUTHORS}", f"hard, {TEXT}", f"soft, {TEXT}", "hard, ours", "soft, ours"]


def method(config: dict) -> str:
    strategy = config["safety"]["strategy"]
    if strategy == "none":
        return "MADDPG"
    if config["safety"]["robust"] or config["safety"]["model"]["drift"]:
        return f"{strategy}, ours"
    return f"{strategy}, {TEXT if config['algo'].get('noise') == 'after_layer' else AUTHORS}"


def values(group, key):
    out = []
    for run in group.runs:
        v = run
        for part in key.split("."):
            v = v[part] if part in v else v.get(key)
            if v is None:
                break
        if v is None:
            v = run.get(key)
        out.append(float(v))
    return out


def labels(keyed: list) -> list[str]:
    """For ``(case, method, group)`` triples: each group's settings that differ from another group
    of the same case and method ("" where it is the only one)."""
    out = []
    for case, name, group in keyed:
        peers = [g for c, n, g in keyed if (c, n) == (case, name)]
        keys = sorted({k for g in peers for k in set(g.settings) | set(group.settings)
                       if g.settings.get(k) != group.settings.get(k)})
        out.append(", ".join(f"{k}={json.loads(group.settings[k]) if k in group.settings else '-'}" for k in keys))
    return out


def main(argv):
    same_code = ()
    if argv[:1] == ["--same-code"]:
        same_code, argv = tuple(argv[1].split(",")), argv[2:]
    collection = collect([Path(r) for r in argv], same_code)
    keyed = []
    for group in collection.groups:
        separation = group.config["env"].get("goal_separation") or 0
        case = group.case + (f", goals {separation:g} apart" if separation else "")  # the authors' goal placement
        keyed.append((case, method(group.config), group))
    rows = {(case, name + (f" [{label}]" if label else "")): group
            for (case, name, group), label in zip(keyed, labels(keyed))}
    lines = ["| case | method | seeds | reward (training) | collisions, training (vs MADDPG) | collisions, test, "
             "per 100 episodes | infeasible episodes, training | new collisions, training | new collisions, test | "
             "training time per run (s) | the paper: reward (95% interval), collisions training, test, infeasible | "
             "our reward inside the paper's interval |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for case in sorted({c for c, _ in rows}):
        base = rows.get((case, "MADDPG"))
        base_mean = statistics.fmean(values(base, "train/collisions_total")) if base else None
        names = sorted((n for c, n in rows if c == case), key=lambda n: (ORDER.index(n.split(" [")[0]), n))
        for name in names:  # a group told apart by a setting (its label) follows its method's row
            group = rows[(case, name)]
            collisions = values(group, "train/collisions_total")
            share = f" ({statistics.fmean(collisions) / base_mean:.1%})" if base_mean else ""
            per100 = [t * 100 / e for t, e in zip(values(group, "test/collisions_total"), values(group, "test/episodes"))]
            strategy = group.config["safety"]["strategy"]
            paper = PAPER.get((case.split(",")[0], strategy)) if name.split(" [")[0] == "MADDPG" or AUTHORS in name \
                or TEXT in name else None
            reward = values(group, "train/reward_mean")
            paper_cell = "-" if paper is None else (f"{paper[0]} ({paper[1][0]}, {paper[1][1]}), {paper[2]}, {paper[3]}"
                                                     + (f", {paper[4]:.1%}" if paper[4] is not None else ""))
            inside = "-" if paper is None else ("yes" if paper[1][0] <= statistics.fmean(reward) <= paper[1][1]
                                                else "no")
            lines.append(" | ".join([
                f"| {case}", name, str(len(group.seeds)), mean_ci(reward),
                mean_ci(collisions, 0) + share, mean_ci(per100, 0),
                mean_ci([100 * v for v in values(group, "train/infeasible_episode_fraction")], 0) + "%",
                mean_ci(values(group, "train/collisions_new"), 0), mean_ci(values(group, "test/collisions_new"), 0),
                mean_ci(values(group, "timing.train_s"), 0), paper_cell, inside]) + " |")
    print("\n".join(lines))
    if collection.skipped:
        print(f"\n(skipped: {collection.skipped})", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
