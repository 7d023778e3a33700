# @package _global_
# Soft MADDPG as the authors' final code runs it (docs/PAPER.md): the paper's rows (Eq. 4: slack + L1
# penalty rho, no drift term, no decay, no robust tightening, no reserve), no action box in the QP
# (VMAS bounds the executed action, so the answer is clipped to [-1, 1]), and the exploration noise
# added before the projection (algo.noise's default; Algorithm 1's text adds it after the layer:
# algo.noise=after_layer). rho = 1000 against 1/2 ||a - a0||^2, as the authors' code solves it.
safety:
  strategy: soft
  rho: 1000.0
  action_box: false
  decay: 1.0
  robust: false
  error_margin: 0.0
  model:
    drift: false
