# @package _global_
# Hard MADDPG as the authors' final code runs it (docs/PAPER.md): the paper's rows (Eq. 3:
# c(x) + g(x)^T a <= C, no drift term, no decay, no robust tightening, no reserve) and the action
# box [-1, 1] in the QP, an infeasible QP executes the clipped raw action, and the exploration noise
# is added before the projection (algo.noise's default; Algorithm 1's text adds it after the layer:
# algo.noise=after_layer).
safety:
  strategy: hard
  infeasible: raw
  decay: 1.0
  robust: false
  error_margin: 0.0
  model:
    drift: false
