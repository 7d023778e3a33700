# Multi-agent SAC (safe_torchrl/algorithms/masac.py, typed by MASACConfig): each agent's tanh-Gaussian
# policy, twin centralized critics Q_i(x, a), a learned temperature (entropy target -2 per agent),
# TorchRL's SACLoss. MADDPG's schedule (replay of executed transitions, 50 updates of 128 per
# iteration, tau 0.01); SAC's usual learning rates 3e-4 (policy, temperature) and 1e-3 (critics).
defaults:
  - masac_schema
  - _self_
name: masac
actor_hidden: [100, 100]
critic_hidden: [256, 256]
actor_lr: 3.0e-4
critic_lr: 1.0e-3
alpha_lr: 3.0e-4
alpha_init: 0.2
gamma: 0.99
tau: 0.01
batch_size: 128
buffer_size: 30000
updates_per_iteration: 50
