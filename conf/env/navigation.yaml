# VMAS navigation with the paper's settings (docs/PAPER.md). Case studies:
#   env.init=unsafe        unsafe initialization (UI)
#   env.disturbance=1.0    exogenous disturbance (ED)
n_agents: 3
init: safe
disturbance: 0.0
max_steps: 300
num_envs: 100
agent_radius: 0.15
u_multiplier: 5.0
max_speed: 0.2
collision_penalty: 0.2
goal_tolerance: 0.02
safe_separation: 0.51
goal_separation: 0.0  # goals uniform; the authors' code keeps them 0.51 apart (the paper_* experiments set it)
spawn_half_width: null  # null: the paper's density at any n_agents, 1.0 * sqrt(n_agents / 3)
