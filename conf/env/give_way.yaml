# @package _global_
# VMAS give_way: two agents swap ends of a corridor 0.4 wide, one must wait in the side room
# (vmas/scenarios/give_way.py). Velocity control (actions are desired velocities, |v| <= 0.5),
# dt 0.05, agents of radius 0.16; walls are VMAS Line entities (8 segments).
# Margins (null: the rule of safe_torchrl/envs/tasks.py, constraint_margins):
#   agent_agent    contact 0.32 + 2 x one-step reach 0.025 (v_range 0.5 x dt 0.05) = 0.37
#   agent_obstacle contact 0.16 + 0.025 = 0.185: in the corridor (walls at y = +-0.2) the
#                  centre keeps within 0.015 of the middle line (the static rows keep no reserve,
#                  safety.static_error_margin = 0: one on both walls would close the corridor).
# What keeps agents off the walls while they explore (docs/NOTES.md, "give_way's wall contacts"):
#   - the scenario clamps each agent's desired velocity to a disc of radius v_range; the layer finds
#     it (WorldGeometry.action_norm) and keeps actions in the octagon inscribed in it;
#   - the static rows' decay is the braking share 0.11 (the controller's force 1.1, dt 0.05, top
#     speed 0.5: one step of full braking sheds 11% of the top speed), not soft's 0.5;
#   - 4 wall rows per agent (safety.obstacle_k's default): with 2, in the corridor both walls are the
#     two nearest segments, and the wall ahead gets its row only within 0.21, too late to stop;
#   - rho 5000: at 500 the soft QP still pays slack on the corridor's two wall rows.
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
  rho: 5000.0
