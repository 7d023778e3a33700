# MADDPG, values of the authors' code (docs/PAPER.md). Typed by MADDPGConfig
# (safe_torchrl/algorithms/maddpg.py).
defaults:
  - maddpg_schema
  - _self_
name: maddpg
actor_hidden: [100, 100]
critic_hidden: [500, 500]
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
