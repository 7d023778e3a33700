#!/bin/bash
# Issue 9's study (docs/RESULTS.md, "Our rows"): unconstrained MADDPG and hard / soft MADDPG with our
# rows (the defaults of conf/safety/{hard,soft}.yaml), 5 seeds the other tables do not use (201-205),
# experiment=default, three cases. Two joblib jobs, one torch thread each. Then the report, with the
# paper's rows (seeds 0-4, docs/runs/default) beside ours.
set -e
cd "$(dirname "$0")/.."
export SAFE_TORCHRL_CACHE=${SAFE_TORCHRL_CACHE:-$PWD/.cache/models}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/study}
SWEEP="-m hydra/launcher=joblib hydra.launcher.n_jobs=2 progress=false threads=1 safety=none,hard,soft seed=201,202,203,204,205"
$PY train.py $SWEEP hydra.sweep.dir=$OUT/nominal
$PY train.py $SWEEP env.init=unsafe safety.margin=0.35 hydra.sweep.dir=$OUT/ui
$PY train.py $SWEEP env.disturbance=1.0 hydra.sweep.dir=$OUT/ed
$PY -m safe_torchrl.report $OUT/nominal $OUT/ui $OUT/ed --out docs/results_table_ours.md --plots docs/figures/ours
$PY -m safe_torchrl.diagnose $OUT/*/*_hard_seed* $OUT/*/*_soft_seed* --json docs/diagnose_ours.json
