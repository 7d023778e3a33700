#!/usr/bin/env bash
# Issue 28: Table 1 at paper scale with the paper presets as the authors' code ran them (noise
# before the layer, paper_soft without the action box), on seeds 21-23, which no other table
# uses. Two joblib jobs, one torch thread each. Run from a clone of the commit a part names.
#   bash docs/study_issue28.sh         the rows with uniform goals, beside our rows in ED (the runs
#                                      in docs/runs/issue28/{table1,ours_ed} ran at 895c30f)
#   bash docs/study_issue28.sh goals   the same paper rows with the authors' goal placement (goals
#                                      0.51 apart, env.goal_separation, which the paper_* experiments
#                                      set from the commit that added it), unconstrained rows first
#   bash docs/study_issue28.sh ours_goals   our ED rows with those goals
#   bash docs/study_issue28.sh goals_rest   the goals part's remaining paper rows, our UI rows and ED hard
#   bash docs/study_issue28.sh decay1_goals our ED soft rows with decay 1 and those goals (beside goals_rest)
#   bash docs/study_issue28.sh target       algo.target_projection false/true, default scale, UI and ED
#   bash docs/study_issue28.sh blocks       the unconstrained rows with the authors' 100-episode blocks
#                                           (collection=episodes), beside table1_goals' fixed-frame ones
#   bash docs/study_issue28.sh blocks_paper the paper's rows with those blocks (paper_* set collection=episodes)
#   bash docs/study_issue28.sh blocks_ours  our rows in those blocks (CASES=paper_ed by default; paper_ed
#                                           takes the decays conf/specialized/ sets for it)
#   bash docs/study_issue28.sh decay_ed     paper-scale ED, seeds 31-32, collected as the ablation's runs were
#                                           (frames): soft at decay 0.75, hard at 0.3, 0.5, 1.0
#   bash docs/study_issue28.sh decay_ed_ref the same seeds and goals: unconstrained (REF_SOFT=1: soft at 0.5, 1.0)
#   bash docs/study_issue28.sh decay_default  default scale, seeds 51-52 (decay_default_scale's): soft at
#                                           0.75 in the nominal case, UI and ED (HARD=0.3,0.5: hard at those decays)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-multirun/issue28}
PY=${PY:-python}
common=(hydra/launcher=joblib hydra.launcher.n_jobs=${JOBS:-2} progress=false threads=1)
if [[ ${1:-} == ours_goals ]]; then  # our rows in ED with the authors' goal placement (beside ours_ed's uniform goals)
  $PY train.py -m "${common[@]}" safety=${SAFETIES:-soft,hard} experiment=paper_ed seed=21,22,23 \
      hydra.sweep.dir="$out/ours_ed_goals"
  exit 0
fi
if [[ ${1:-} == blocks ]]; then  # exactly 8000 episodes, each env reset at each block's start
  $PY train.py -m "${common[@]}" safety=${SAFETIES:-none} collection=episodes experiment=paper_ui,paper_ed \
      seed=21,22,23 hydra.sweep.dir="$out/${NAME:-blocks}"
  exit 0
fi
if [[ ${1:-} == blocks_paper ]]; then  # the paper's rows the same way (the paper_* experiments set it from here on)
  $PY train.py -m "${common[@]}" safety=paper_hard,paper_soft experiment=paper_ui,paper_ed seed=21,22,23 \
      hydra.sweep.dir="$out/blocks_paper"
  exit 0
fi
if [[ ${1:-} == blocks_ours ]]; then  # our rows in the same blocks, ED with its specialized decays (conf/specialized)
  $PY train.py -m "${common[@]}" safety=${SAFETIES:-soft,hard} experiment=${CASES:-paper_ed} seed=21,22,23 \
      hydra.sweep.dir="$out/blocks_ours"
  exit 0
fi
if [[ ${1:-} == decay_ed ]]; then  # which decay removes our rows' ED reward cost, on seeds no table uses
  # collection=frames, as the ablation's runs (docs/runs/issue28/ablation: none, soft at 0.5 and 1.0) collected
  $PY train.py -m "${common[@]}" experiment=paper_ed collection=frames safety=soft safety.decay=0.75 seed=31,32 \
      hydra.sweep.dir="$out/decay_ed_soft"
  $PY train.py -m "${common[@]}" experiment=paper_ed collection=frames safety=hard safety.decay=0.3,0.5,1.0 \
      seed=31,32 hydra.sweep.dir="$out/decay_ed_hard"
  exit 0
fi
if [[ ${1:-} == decay_ed_ref ]]; then  # decay_ed's references with the authors' goals (the ablation's goals were uniform)
  $PY train.py -m "${common[@]}" experiment=paper_ed collection=frames safety=none seed=31,32 \
      hydra.sweep.dir="$out/decay_ed_none"
  if [[ -n ${REF_SOFT:-} ]]; then
    $PY train.py -m "${common[@]}" experiment=paper_ed collection=frames safety=soft safety.decay=0.5,1.0 \
        seed=31,32 hydra.sweep.dir="$out/decay_ed_soft_ref"
  fi
  exit 0
fi
if [[ ${1:-} == decay_default ]]; then  # the same decays at the default scale, every case
  for case in nominal ui ed; do
    extra=(); [[ $case == ui ]] && extra=(env.init=unsafe safety.margin=0.35); [[ $case == ed ]] && extra=(env.disturbance=1.0)
    $PY train.py -m "${common[@]}" "${extra[@]}" safety=soft safety.decay=0.75 seed=51,52 \
        hydra.sweep.dir="$out/decay_default_soft/$case"
    if [[ -n ${HARD:-} ]]; then
      $PY train.py -m "${common[@]}" "${extra[@]}" safety=hard safety.decay=$HARD seed=51,52 \
          hydra.sweep.dir="$out/decay_default_hard/$case"
    fi
  done
  exit 0
fi
if [[ ${1:-} == target ]]; then  # the TD target through the layer or not, default scale, seeds no table uses
  $PY train.py -m "${common[@]}" safety=soft env.disturbance=1.0 algo.target_projection=false,true seed=61,62 \
      hydra.sweep.dir="$out/target_ed"
  $PY train.py -m "${common[@]}" safety=soft env.init=unsafe algo.target_projection=false,true seed=61,62 \
      hydra.sweep.dir="$out/target_ui"
  exit 0
fi
if [[ ${1:-} == decay1_goals ]]; then  # our soft rows in ED with decay 1 (the ablation's pick), the authors' goals
  $PY train.py -m hydra/launcher=joblib hydra.launcher.n_jobs=${JOBS:-1} progress=false threads=1 safety=soft \
      safety.decay=1.0 experiment=paper_ed seed=21,22,23 hydra.sweep.dir="$out/ours_ed_goals_decay1"
  exit 0
fi
if [[ ${1:-} == goals_rest ]]; then  # the goals part's jobs 8-17 (its sweep stopped after job 7), then our UI
  # rows and ED hard rows with those goals (fcb8a3b: the same numbers as e8d9695, checked on a smoke run)
  $PY train.py -m "${common[@]}" safety=paper_hard experiment=paper_ui,paper_ed seed=21,22,23 \
      hydra.sweep.dir="$out/table1_goals_hard"
  $PY train.py -m "${common[@]}" safety=paper_soft experiment=paper_ed seed=21,22,23 \
      hydra.sweep.dir="$out/table1_goals_soft_ed"
  $PY train.py -m "${common[@]}" safety=paper_soft experiment=paper_ui seed=23 hydra.sweep.dir="$out/table1_goals_soft_ui23"
  $PY train.py -m "${common[@]}" safety=hard,soft experiment=paper_ui seed=21,22,23 hydra.sweep.dir="$out/ours_ui_goals"
  $PY train.py -m "${common[@]}" safety=hard experiment=paper_ed seed=21,22,23 hydra.sweep.dir="$out/ours_ed_goals_hard"
  exit 0
fi
if [[ ${1:-} == goals ]]; then
  $PY train.py -m "${common[@]}" safety=none,paper_soft,paper_hard experiment=paper_ui,paper_ed seed=21,22,23 \
      hydra.sweep.dir="$out/table1_goals"
  $PY docs/table1.py "$out/table1_goals" > docs/results_table_issue28_goals.md
  exit 0
fi
$PY train.py -m "${common[@]}" experiment=paper_ui,paper_ed safety=none,paper_hard,paper_soft seed=21,22,23 \
    hydra.sweep.dir="$out/table1"
$PY train.py -m "${common[@]}" experiment=paper_ed safety=hard,soft seed=21,22,23 hydra.sweep.dir="$out/ours_ed"
$PY docs/table1.py "$out/table1" "$out/ours_ed" > docs/results_table_issue28_table1.md
