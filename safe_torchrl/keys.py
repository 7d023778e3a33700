"""The TensorDict keys the project reads and writes, in one place."""

AGENTS = "agents"
OBSERVATION = (AGENTS, "observation")
ACTION = (AGENTS, "action")
REWARD = (AGENTS, "reward")
DONE = (AGENTS, "done")  # per-agent copies of the env's flags, for the loss
TERMINATED = (AGENTS, "terminated")
# Written by safe_torchrl.envs.world.WorldState, read from the VMAS world for every scenario:
AGENT_STATE = (AGENTS, "state")  # [*B, N, 4]: each agent's position and velocity
WORLD = "world"
SEGMENTS = (WORLD, "segments")  # [*B, M, 4]: the static entities' boundary segments (x1, y1, x2, y2)
# What the env actually applied (after the safety layer, the clamp and the scenario's
# process_action, e.g. a disturbance), in action units; in each step's "next".
EXECUTED_ACTION = (AGENTS, "executed_action")

# Written by the exploration noise (before clipping), for telemetry.
EXPLORATION_NOISE = (AGENTS, "exploration_noise")

# Written by the safety layer.
RAW_ACTION = (AGENTS, "raw_action")  # the action before projection
SAFETY = "safety"
SLACK = (SAFETY, "slack")  # [*B, K]
INFEASIBLE = (SAFETY, "infeasible")  # [*B] bool
INTERVENTION = (SAFETY, "intervention")  # [*B], ||safe - raw||
# [E, T] bool: the steps a block collected with ``collection=episodes`` keeps (each env's first
# episode); TorchRL's collectors name their own valid-step mask the same way.
COLLECTED = ("collector", "mask")
