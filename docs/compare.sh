#!/bin/bash
cd /work/main
export SAFE_TORCHRL_CACHE=/work/main/.cache/models
.venv/bin/python train.py -m env.init=unsafe safety.margin=0.35 safety=none,hard,soft seed=0 safety.solver=batched progress=false hydra.sweep.dir=multirun/compare_ui
.venv/bin/python train.py -m env.disturbance=1.0 safety=none,hard,soft seed=0 safety.solver=batched progress=false hydra.sweep.dir=multirun/compare_ed
