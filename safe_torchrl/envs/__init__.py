"""Environments: VMAS navigation with the paper's settings."""
from safe_torchrl.envs.navigation import SafeNavigation, make_env, per_agent_flags

__all__ = ["SafeNavigation", "make_env", "per_agent_flags"]
