# Independent DDPG: MADDPG's actors, exploration and schedule, with a local critic per agent
# Q_i(o_i, a_i) (safe_torchrl/algorithms/iddpg.py, typed by IDDPGConfig). The critics read one
# agent's observation and action each instead of the team's, so they are smaller than MADDPG's.
defaults:
  - iddpg_schema
  - _self_
name: iddpg
actor_hidden: [100, 100]
critic_hidden: [128, 128]
actor_lr: 1.0e-4
critic_lr: 1.0e-3
gamma: 0.99
tau: 0.01
batch_size: 128
buffer_size: 30000
updates_per_iteration: 50
ou_theta: 0.15
ou_sigma_init: 0.7
ou_sigma_end: 0.05
