# Hard MADDPG: project onto the linearized safe set (Eq. 3); an infeasible QP executes the action of
# least total row violation (docs/RESULTS.md, issue 18: far fewer new collisions than the raw action).
# Our rows (docs/RESULTS.md, issue 9): drift term, barrier decay 0.3, robust to env.disturbance,
# 0.02 reserve for model error. The paper's rows: safety=paper_hard.
strategy: hard
infeasible: least_violation
decay: 0.3
robust: true
error_margin: 0.02
model:
  drift: true
  # A faster fit than the paper's (lr 5e-4, 100 epochs): a 4x larger step and early stopping on the
  # validation loss (docs/BENCHMARKS.md, "Constraint-model fit"; docs/NOTES.md, issue 17).
  lr: 2.0e-3
  patience: 5
