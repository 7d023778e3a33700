# Soft MADDPG: slack + L1 penalty rho (Eq. 4); always feasible.
# Our rows (docs/RESULTS.md, issue 9): drift term, barrier decay 0.5, robust to env.disturbance,
# 0.02 reserve for model error. The paper's rows: safety=paper_soft.
strategy: soft
margin: 0.33
rho: 1000.0
decay: 0.5
robust: true
error_margin: 0.02
model:
  drift: true
