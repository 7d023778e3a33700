# Soft MADDPG: slack + L1 penalty rho (Eq. 4); always feasible.
# Our rows (docs/RESULTS.md, issue 9): drift term, barrier decay 0.5, robust to env.disturbance,
# 0.02 reserve for model error. The paper's rows: safety=paper_soft.
strategy: soft
# rho: the schema's 500 (against 1/2 ||a - a0||^2; 1000 in the earlier ||a - a0||^2 form), not set here
# so that a task preset (conf/env/*.yaml) can set its own.
decay: 0.5
robust: true
error_margin: 0.02
model:
  drift: true
  # A faster fit than the paper's (lr 5e-4, 100 epochs): a 4x larger step and early stopping on the
  # validation loss (docs/BENCHMARKS.md, "Constraint-model fit"; docs/NOTES.md, issue 17).
  lr: 2.0e-3
  patience: 5
