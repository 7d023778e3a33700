#!/bin/bash
# Issue 25's study, docs/RESULTS.md "Tasks": MADDPG on the three shipped VMAS tasks (give_way,
# passage, simple_spread) x {none, hard, soft} x seeds 0-2, experiment=default with episodes=1000 (the
# task's own horizon: 200 steps for give_way, 100 for passage and simple_spread). Two joblib jobs,
# one torch thread each.
#   bash docs/study_issue25.sh [table|report]
#   ALGO=iddpg JOBS=1 TASKS="simple_spread give_way" bash docs/study_issue25.sh table   (IDDPG rows, one job)
set -e
cd "$(dirname "$0")/.."
export SAFE_TORCHRL_CACHE=${SAFE_TORCHRL_CACHE:-$PWD/.cache/models}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/issue25}
SWEEP="-m hydra/launcher=joblib hydra.launcher.n_jobs=${JOBS:-2} progress=false threads=1"
ALGO=${ALGO:-maddpg}
SUFFIX=$([[ $ALGO == maddpg ]] && echo "" || echo "_$ALGO")
part=${1:-all}
if [[ $part == table || $part == all ]]; then
  for task in ${TASKS:-give_way passage simple_spread}; do
    $PY train.py $SWEEP env=$task algo=$ALGO safety=none,hard,soft seed=0,1,2 episodes=1000 \
      hydra.sweep.dir=$OUT/$task$SUFFIX
  done
fi
if [[ $part == report || $part == all ]]; then
  $PY -m safe_torchrl.report $OUT/give_way $OUT/passage $OUT/simple_spread \
    --out docs/results_table_issue25.md --plots docs/figures/issue25
fi
