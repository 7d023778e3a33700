# @package _global_
# Soft MADDPG as the paper runs it: the paper's rows (Eq. 4: slack + L1 penalty rho, no drift
# term, no decay, no robust tightening, no reserve) and Algorithm 1's order (the exploration noise
# is added after the layer, to the safe action). rho = 1000 against 1/2 ||a - a0||^2, as the
# authors' code solves it (docs/PAPER.md).
safety:
  strategy: soft
  rho: 1000.0
  decay: 1.0
  robust: false
  error_margin: 0.0
  model:
    drift: false
algo:
  noise: after_layer
