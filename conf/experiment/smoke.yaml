# @package _global_
# The whole pipeline in well under a minute: tiny everything.
experiment: smoke
episodes: 8
test_episodes: 4
test_episodes_periodic: 4
progress: false
env:
  num_envs: 4
  max_steps: 20
safety:
  model:
    episodes: 20
    steps_per_episode: 20
    num_envs: 10
    epochs: 2
algo:  # keys every learner has (the replay and PPO settings keep their defaults: still seconds)
  actor_hidden: [16]
  critic_hidden: [32]
