# @package _global_
# VMAS give_way: two agents swap ends of a corridor 0.4 wide, one must wait in the side room
# (vmas/scenarios/give_way.py). Velocity control (actions are desired velocities, |v| <= 0.5),
# dt 0.05, agents of radius 0.16; walls are VMAS Line entities (8 segments).
# Margins (null: the rule of safe_torchrl/envs/tasks.py, constraint_margins):
#   agent_agent    contact 0.32 + 2 x one-step reach 0.025 (v_range 0.5 x dt 0.05) = 0.37
#   agent_obstacle contact 0.16 + 0.025 = 0.185: in the corridor (walls at y = +-0.2) the
#                  centre keeps within 0.015 of the middle line (the static rows keep no reserve,
#                  safety.static_error_margin = 0: one on both walls would close the corridor).
env:
  task: vmas
  scenario: give_way
  scenario_kwargs: {}
  n_agents: null
  max_steps: 200  # ~2x the 4.6 corridor length at full speed (0.5 x dt 0.05 per step)
safety:
  model:
    # The shared pair network on the world's state (the pair's own frame), not the paper's per-pair
    # networks, which must learn the distance's geometry from the raw joint observation. On passage
    # the per-pair model's error near the margin had a p99 of 0.07 (48 of 51 new test contacts), the
    # pairwise one's 1e-4 (docs/NOTES.md, "Tasks own their world").
    kind: pairwise
  constraints: [agent_agent, agent_obstacle]
  margin: null
  obstacle_margin: null
