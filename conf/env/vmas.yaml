# @package _global_
# Any VMAS scenario: python train.py env=vmas env.scenario=<name> [+env.scenario_kwargs.<key>=<value> ...]
# <name>: one of VMAS's (vmas.scenarios: give_way, passage, simple_spread, wheel, ...) or a Scenario
# subclass of your own as 'package.module:ClassName' (README, "Your own task"). Sizes come from the
# env's specs, radii, obstacles and bounds from the VMAS world (safe_torchrl/envs/world.py); the
# horizon env.max_steps is a truncation. The layer's rows default to agent_agent with the margin
# null: contact distance plus two agents' one-step reach (safe_torchrl/envs/tasks.py).
env:
  task: vmas
  scenario: null
  scenario_kwargs: {}
  n_agents: null  # null: the scenario's own team; a number is passed as its n_agents keyword
  max_steps: 100
safety:
  model:
    # The shared pair network on the world's state (the pair's own frame), not the paper's per-pair
    # networks, which must learn the distance's geometry from the raw joint observation. On passage
    # the per-pair model's error near the margin had a p99 of 0.07 (48 of 51 new test contacts), the
    # pairwise one's 1e-4 (docs/NOTES.md, "Tasks own their world").
    kind: pairwise
  constraints: [agent_agent]
  margin: null
