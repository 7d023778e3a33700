# @package _global_
# Hard MADDPG as the paper runs it: the paper's rows (Eq. 3: c(x) + g(x)^T a <= C, no drift term,
# no decay, no robust tightening, no reserve), an infeasible QP executes the clipped raw action,
# and Algorithm 1's order (the exploration noise is added after the layer) (docs/PAPER.md).
safety:
  strategy: hard
  infeasible: raw
  decay: 1.0
  robust: false
  error_margin: 0.0
  model:
    drift: false
algo:
  noise: after_layer
