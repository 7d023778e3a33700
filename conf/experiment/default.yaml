# @package _global_
# Something meaningful on a 2-core CPU in at most 10 minutes: 2000 episodes, a
# smaller constraint-model fit, and gradient-norm clipping (beyond the paper:
# without it the unconstrained critic diverged late in a 2000-episode UI run,
# see docs/RESULTS.md).
experiment: default
episodes: 2000
safety:
  model:
    episodes: 1000
    epochs: 20
algo:
  max_grad_norm: 1.0
