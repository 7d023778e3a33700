#!/bin/bash
# Issue 26's study. Part 1: the PPO settings sweep (MAPPO, no layer, nominal case, seeds 100-101,
# which no table uses): algo.epochs x algo.actor_lr, the rest at conf/algo/mappo.yaml's values.
# Part 2: the "Algorithms" table of docs/RESULTS.md: UI and ED x {MADDPG, IDDPG, MAPPO, IPPO, MASAC} x
# {none, soft}, plus {MAPPO, IPPO} x lagrangian, seeds 0-2, experiment=default (2000 episodes =
# 600,000 env steps for every algorithm). Two joblib jobs, one torch thread each.
#   bash docs/study_issue26.sh [sweep|table|masac|report]   (table includes masac)
#   CASES=ed bash docs/study_issue26.sh table                (one case study only: ui or ed)
set -e
cd "$(dirname "$0")/.."
export SAFE_TORCHRL_CACHE=${SAFE_TORCHRL_CACHE:-$PWD/.cache/models}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/issue26}
SWEEP="-m hydra/launcher=joblib hydra.launcher.n_jobs=2 progress=false threads=1"
part=${1:-all}
if [[ $part == sweep || $part == all ]]; then
  $PY train.py $SWEEP algo=mappo safety=none seed=100,101 algo.epochs=5,10,20 algo.actor_lr=3e-4,1e-3 \
    hydra.sweep.dir=$OUT/sweep
fi
# (The UI MADDPG and IDDPG runs were made at commit 7381a74, the rest at the commit after the
# review fixes; those fixes touch the on-policy telemetry, MASAC and validation only.)
if [[ $part == table || $part == all ]]; then
  for case in "ui env.init=unsafe" "ed env.disturbance=1.0"; do
    set -- $case
    [[ ${CASES:-ui ed} == *$1* ]] || continue
    [[ -d $OUT/$1 && ${SKIP_DONE:-0} == 1 ]] || \
      $PY train.py $SWEEP $2 algo=maddpg,iddpg safety=none,soft seed=0,1,2 hydra.sweep.dir=$OUT/$1
    $PY train.py $SWEEP $2 algo=mappo,ippo safety=none,soft seed=0,1,2 hydra.sweep.dir=$OUT/${1}_ppo
    $PY train.py $SWEEP $2 algo=mappo,ippo safety=lagrangian seed=0,1,2 hydra.sweep.dir=$OUT/${1}_lagrangian
  done
fi
if [[ $part == masac || $part == table || $part == all ]]; then
  [[ ${CASES:-ui ed} != *ui* ]] || \
    $PY train.py $SWEEP env.init=unsafe algo=masac safety=none,soft seed=0,1,2 hydra.sweep.dir=$OUT/ui_masac
  [[ ${CASES:-ui ed} != *ed* ]] || \
    $PY train.py $SWEEP env.disturbance=1.0 algo=masac safety=none,soft seed=0,1,2 hydra.sweep.dir=$OUT/ed_masac
fi
if [[ $part == report || $part == all ]]; then
  $PY -m safe_torchrl.report $OUT/ui $OUT/ui_ppo $OUT/ui_lagrangian $OUT/ui_masac $OUT/ui_mappo_fix $OUT/ed $OUT/ed_ppo \
    $OUT/ed_lagrangian $OUT/ed_masac \
    --out docs/results_table_issue26.md \
    --plots docs/figures/issue26
fi
