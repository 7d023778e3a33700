# The Lagrangian baseline (PPO-Lagrangian, as MAPPO-L), for algo=mappo|ippo: no layer. A step costs an
# agent 1 when it ends inside a margin of safety.constraints (navigation: within safety.margin of
# another agent); a cost value network and GAE give A_c;
# the policy maximizes (A_r - lambda A_c) / (1 + lambda); lambda follows dual ascent on the
# iteration's cost per episode and agent against cost_budget (safe_torchrl/algorithms/ppo.py).
strategy: lagrangian
# The cost set is what the layers keep agents out of: every kind in safety.constraints with its margin
# (navigation: within safety.margin = 0.33 of another agent; a task preset's rows and margins elsewhere).
cost_budget: 0.0
lambda_init: 0.0
lambda_lr: 0.05
