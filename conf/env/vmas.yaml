# @package _global_
# Any VMAS scenario: python train.py env=vmas env.scenario=<name> [env.scenario_kwargs={...}]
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
  constraints: [agent_agent]
  margin: null
