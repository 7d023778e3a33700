# MAPPO (safe_torchrl/algorithms/ppo.py, typed by MAPPOConfig): a shared tanh-Gaussian policy,
# each agent's value from the joint observation, TorchRL's ClipPPOLoss with GAE. The safety layer is
# part of the env for it (the ratio uses the sampled action). Values: BenchMARL's and TorchRL's
# multi-agent PPO defaults (clip 0.2, GAE gamma 0.99, shared parameters, gradient norm 1), with
# epochs (20) and the policy's learning rate (1e-3) from docs/RESULTS.md's "PPO settings" sweep.
defaults:
  - mappo_schema
  - _self_
name: mappo
share_params: true
actor_hidden: [64, 64]
critic_hidden: [64, 64]
actor_lr: 1.0e-3
critic_lr: 1.0e-3
gamma: 0.99
lmbda: 0.95
clip_epsilon: 0.2
entropy_coeff: 1.0e-3
normalize_advantage: true
epochs: 20
minibatch_size: 3000
max_grad_norm: 1.0
