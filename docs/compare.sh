#!/bin/bash
# The comparison of docs/RESULTS.md with the paper's rows (safety=paper_hard, paper_soft; until issue 9
# these were safety=hard, soft): none / hard / soft MADDPG, 5 seeds each, at
# experiment=default (2000 episodes) in three cases: nominal (safe init, no
# disturbance), UI (unsafe init, margin 0.35 as in the paper's UI runs) and ED
# (disturbance 1.0); then one seed of each strategy at paper scale (8000 episodes,
# the paper's 5000-episode constraint-model fit). Two joblib jobs, one torch thread
# each. Then the report over every run directory.
set -e
cd "$(dirname "$0")/.."
export SAFE_TORCHRL_CACHE=${SAFE_TORCHRL_CACHE:-$PWD/.cache/models}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/results}
SWEEP="-m hydra/launcher=joblib hydra.launcher.n_jobs=2 progress=false threads=1"
SEEDS=0,1,2,3,4
$PY train.py $SWEEP safety=none,paper_hard,paper_soft seed=$SEEDS hydra.sweep.dir=$OUT/nominal
$PY train.py $SWEEP env.init=unsafe safety.margin=0.35 safety=none,paper_hard,paper_soft seed=$SEEDS hydra.sweep.dir=$OUT/ui
$PY train.py $SWEEP env.disturbance=1.0 safety=none,paper_hard,paper_soft seed=$SEEDS hydra.sweep.dir=$OUT/ed
$PY train.py $SWEEP experiment=paper_ui safety=none,paper_hard,paper_soft seed=0 hydra.sweep.dir=$OUT/paper_ui
$PY train.py $SWEEP experiment=paper_ed safety=none,paper_hard,paper_soft seed=0 hydra.sweep.dir=$OUT/paper_ed
# The tables and figures of docs/RESULTS.md (the committed copies of these runs' metrics.json
# and overrides are under docs/runs/; the report reads either).
$PY -m safe_torchrl.report $OUT/nominal $OUT/ui $OUT/ed --out docs/results_table.md --plots docs/figures
$PY -m safe_torchrl.report $OUT/paper_ui $OUT/paper_ed --out docs/results_table_paper.md --plots docs/figures/paper
