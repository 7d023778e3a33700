# Soft MADDPG with the paper's rows (Eq. 4): slack + L1 penalty rho, no drift term, no decay,
# no robust tightening, no reserve.
strategy: soft
margin: 0.33
rho: 1000.0
decay: 1.0
robust: false
error_margin: 0.0
model:
  drift: false
