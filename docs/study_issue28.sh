#!/usr/bin/env bash
# Issue 28: Table 1 at paper scale with the paper presets as the authors' code ran them (noise
# before the layer, paper_soft without the action box), on seeds 21-23, which no other table
# uses, beside our rows in ED. Two joblib jobs, one torch thread each. Run from a clone of the
# commit it names (c0c99f8 or later; the runs in docs/runs/issue28 ran at 895c30f).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-multirun/issue28}
common=(hydra/launcher=joblib hydra.launcher.n_jobs=2 progress=false threads=1)
python train.py -m "${common[@]}" experiment=paper_ui,paper_ed safety=none,paper_hard,paper_soft seed=21,22,23 \
    hydra.sweep.dir="$out/table1"
python train.py -m "${common[@]}" experiment=paper_ed safety=hard,soft seed=21,22,23 hydra.sweep.dir="$out/ours_ed"
python docs/table1.py "$out/table1" "$out/ours_ed" > docs/results_table_issue28_table1.md
