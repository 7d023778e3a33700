"""Environments: VMAS navigation with the paper's settings."""
from safe_torchrl.envs.navigation import SafeNavigation, make_env

__all__ = ["SafeNavigation", "make_env"]
