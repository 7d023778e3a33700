#!/bin/bash
# The strategy comparison of docs/RESULTS.md: one seed, 2000 episodes (experiment=default),
# unsafe initialization (UI, margin 0.35 as in the paper's UI runs) and exogenous disturbance (ED).
set -e
cd "$(dirname "$0")/.."
export SAFE_TORCHRL_CACHE=${SAFE_TORCHRL_CACHE:-$PWD/.cache/models}
.venv/bin/python train.py -m env.init=unsafe safety.margin=0.35 safety=none,hard,soft seed=0 progress=false hydra.sweep.dir=multirun/ui
.venv/bin/python train.py -m env.disturbance=1.0 safety=none,hard,soft seed=0 progress=false hydra.sweep.dir=multirun/ed
.venv/bin/python -m safe_torchrl.report multirun/ui multirun/ed --out docs/results_table.md --plots docs/figures
