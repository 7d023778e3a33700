# @package _global_
# VMAS passage: five agents in a cross formation cross a wall of 20 boxes through one gap
# (vmas/scenarios/passage.py), arena [-1, 1]^2 (x_semidim = y_semidim = 1), agents of radius
# 0.0333, force control u_multiplier 0.7, dt 0.1, drag 0.25.
# Margins:
#   agent_agent    0.09: the rule (contact 0.0667 + 2 x one-step reach 0.028 = 0.123) would
#                  forbid the scenario's own formation, whose neighbours sit 0.1 apart; 0.09 is
#                  contact plus 0.023, under one step's reach.
#   agent_obstacle 0.045: the rule (contact 0.0333 + reach 0.028, the terminal speed 0.7 / 1 x 0.1 / 0.25
#                  = 0.28 times dt) gives 0.061, more than half the gap (one box, 0.103 wide: 0.0515),
#                  which would close it; 0.045 leaves the centre a band of +-0.0065 through the gap.
#   arena          the rule, 0.061
env:
  task: vmas
  scenario: passage
  scenario_kwargs: {}
  n_agents: null
  max_steps: 100
safety:
  model:
    # The shared pair network on the world's state (the pair's own frame), not the paper's per-pair
    # networks, which must learn the distance's geometry from the raw joint observation. On passage
    # the per-pair model's error near the margin had a p99 of 0.07 (48 of 51 new test contacts), the
    # pairwise one's 1e-4 (docs/NOTES.md, "Tasks own their world").
    kind: pairwise
  constraints: [agent_agent, agent_obstacle, arena]
  margin: 0.09
  obstacle_margin: 0.045
  arena_margin: null
