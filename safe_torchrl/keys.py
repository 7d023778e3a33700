"""The TensorDict keys the project reads and writes, in one place."""

AGENTS = "agents"
OBSERVATION = (AGENTS, "observation")
ACTION = (AGENTS, "action")
REWARD = (AGENTS, "reward")
DONE = (AGENTS, "done")  # per-agent copies of the env's flags, for the loss
TERMINATED = (AGENTS, "terminated")
# What the env actually applied (after the safety layer and the disturbance),
# reported by the scenario every step as an info entry.
EXECUTED_ACTION = (AGENTS, "info", "executed_action")

# Written by the exploration noise (before clipping), for telemetry.
EXPLORATION_NOISE = (AGENTS, "exploration_noise")

# Written by the safety layer.
RAW_ACTION = (AGENTS, "raw_action")  # the action before projection
SAFETY = "safety"
SLACK = (SAFETY, "slack")  # [*B, K]
INFEASIBLE = (SAFETY, "infeasible")  # [*B] bool
INTERVENTION = (SAFETY, "intervention")  # [*B], ||safe - raw||
