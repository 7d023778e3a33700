# Soft MADDPG: slack + L1 penalty rho (Eq. 4); always feasible.
strategy: soft
margin: 0.33
rho: 1000.0
