# @package _global_
# Many agents on a 2-core CPU (docs/RESULTS.md, "Many agents"): use with env.n_agents=10 or 20.
# The default experiment's budget per run, halved (1000 episodes), a pairwise constraint model
# fitted once on 3 agents (it serves every team size), and rows for each agent's 4 nearest
# neighbours only. The arena grows with the team (env.spawn_half_width=null: the paper's density).
experiment: scale
episodes: 1000
safety:
  neighbours:
    k: 4
  model:
    kind: pairwise
    fit_agents: 3
    episodes: 1000
    epochs: 20
algo:
  max_grad_norm: 1.0
