#!/bin/bash
# Issue 18's runs (docs/RESULTS.md, "Issue 18"). Two joblib jobs, one torch thread each.
# 1. The choices for our rows, at the default scale (2000 episodes), UI, on seeds no table had used
#    (401-403): hard's safety.infeasible (raw | least_violation) and, for hard and soft, where the
#    exploration noise goes (algo.noise before_layer | after_layer).
# 2. The paper-scale table (8000 episodes), UI and ED, seeds 11-13: unconstrained, the paper's
#    algorithm (safety=paper_hard|paper_soft: the paper's rows, noise after the layer) and ours
#    (safety=hard|soft). Ours run last, once docs/runs/issue18/hard_infeasible names hard's
#    default and docs/runs/issue18/our_noise the noise order (chosen from part 1; the script waits for both;
#    the committed files hold the choices the data made: least_violation, before_layer).
set -e
cd "$(dirname "$0")/.."
export SAFE_TORCHRL_CACHE=${SAFE_TORCHRL_CACHE:-$PWD/.cache/models}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/issue18}
JOBS="threads=1 progress=false hydra/launcher=joblib hydra.launcher.n_jobs=2"
if [ "${PART:-1}" -le 1 ]; then
  $PY train.py -m env.init=unsafe safety.margin=0.35 safety=hard safety.infeasible=raw,least_violation \
      algo.noise=before_layer,after_layer seed=401,402,403 $JOBS hydra.sweep.dir=$OUT/choices_hard
  $PY train.py -m env.init=unsafe safety.margin=0.35 safety=soft algo.noise=before_layer,after_layer \
      seed=401,402,403 $JOBS hydra.sweep.dir=$OUT/choices_soft
fi
if [ "${PART:-1}" -le 2 ]; then
  $PY train.py -m experiment=paper_ui,paper_ed safety=none,paper_hard,paper_soft seed=11,12,13 $JOBS \
      hydra.sweep.dir=$OUT/paper_rows
fi
while [ ! -f docs/runs/issue18/hard_infeasible ]; do sleep 30; done
while [ ! -f docs/runs/issue18/our_noise ]; do sleep 30; done
$PY train.py -m experiment=paper_ui,paper_ed safety=hard,soft safety.infeasible=$(cat docs/runs/issue18/hard_infeasible) \
    algo.noise=$(cat docs/runs/issue18/our_noise) \
    seed=11,12,13 $JOBS hydra.sweep.dir=$OUT/our_rows
