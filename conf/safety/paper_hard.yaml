# Hard MADDPG with the paper's rows: c(x) + g(x)^T a <= C (Eq. 3), no drift term, no decay,
# no robust tightening, no reserve; infeasible -> clipped raw action.
strategy: hard
margin: 0.33
decay: 1.0
robust: false
error_margin: 0.0
model:
  drift: false
