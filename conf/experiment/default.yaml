# @package _global_
# Something meaningful on a 2-core CPU in at most 10 minutes.
experiment: default
episodes: 2000
safety:
  model:
    episodes: 1000
    epochs: 20
