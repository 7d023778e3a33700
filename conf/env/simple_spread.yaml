# @package _global_
# VMAS's port of MPE simple_spread (vmas/scenarios/mpe/simple_spread.py), the paper's
# environment family: N agents (default 3; env.n_agents=N) cover N landmarks, reward shared,
# agents of radius 0.15 collide; dt 0.1, drag 0.25, unit force, no speed cap, unbounded world.
# Margin (null: the rule): agent_agent contact 0.30 + 2 x one-step reach 0.04 (terminal speed
# 1 x 0.1 / 0.25 = 0.4 x dt) = 0.38.
env:
  task: vmas
  scenario: simple_spread
  scenario_kwargs: {}
  n_agents: null
  max_steps: 100  # MPE's 25 steps are too few to cross the arena at dt 0.1
safety:
  model:
    # The shared pair network on the world's state (the pair's own frame), not the paper's per-pair
    # networks, which must learn the distance's geometry from the raw joint observation. On passage
    # the per-pair model's error near the margin had a p99 of 0.07 (48 of 51 new test contacts), the
    # pairwise one's 1e-4 (docs/NOTES.md, "Tasks own their world").
    kind: pairwise
  constraints: [agent_agent]
  margin: null
