#!/bin/bash
# Issue 11's scale runs (docs/RESULTS.md, "Many agents"): unconstrained and soft MADDPG at 10 and 20
# agents, experiment=scale (1000 episodes; a pairwise constraint model fitted once on 3 agents; rows
# for each agent's 4 nearest neighbours), seeds 0 and 1. Two joblib jobs, one torch thread each.
set -e
cd "$(dirname "$0")/.."
export SAFE_TORCHRL_CACHE=${SAFE_TORCHRL_CACHE:-$PWD/.cache/models}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-multirun/scale}
$PY train.py -m experiment=scale env.n_agents=10,20 safety=none,soft seed=0,1 threads=1 progress=false \
    hydra/launcher=joblib hydra.launcher.n_jobs=2 hydra.sweep.dir=$OUT
$PY -m safe_torchrl.report $OUT --out docs/results_table_scale.md --plots docs/figures/scale
