#!/usr/bin/env bash
# Issue 30, first measurements (docs/RESULTS.md, "Train small, deploy large"): MADDPG trained on 8
# agents with the nearest-k observation (experiment=scale: 1000 episodes, a pairwise model fitted on 3
# agents, 4 nearest rows), without and with the soft layer, then deployed at 8 to 256 agents.
#   bash docs/study_issue30.sh            # both steps
#   bash docs/study_issue30.sh deploy     # the deployments only (the trained runs exist; done ones are kept)
#   SIZES="8 16 32 64 128" bash docs/study_issue30.sh deploy   # these team sizes only
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=multirun/issue30
if [ "${1:-all}" != deploy ]; then
  $PY train.py -m experiment=scale env.n_agents=8 env.observation=nearest safety=none,soft seed=0 \
      hydra/launcher=joblib hydra.launcher.n_jobs=2 threads=1 progress=false hydra.sweep.dir=$OUT/train
fi
# few envs at the large sizes: the layer's dense QP grows with the team (docs/RESULTS.md says how)
declare -A EPISODES=([8]=10 [16]=10 [32]=10 [64]=10 [128]=4 [256]=2)
for run in $OUT/train/*/; do
  trained=$(basename "$run" | sed 's/.*_\(none\|soft\)_seed.*/\1/')
  for layer in none soft; do
    for n in ${SIZES:-8 16 32 64 128 256}; do
      out="$OUT/deploy/trained_${trained}_deployed_${layer}_n${n}.json"
      if [ -f "$out" ]; then continue; fi  # done by an earlier call
      $PY -m safe_torchrl.evaluate "$run" --n-agents "$n" --episodes "${EPISODES[$n]}" --safety "$layer" > /dev/null
      mkdir -p "$OUT/deploy"
      cp "$run/eval.json" "$out"
    done
  done
done
