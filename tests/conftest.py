"""Shared fixtures: a small real data set D from the env and a tiny constraint model fitted on it.

Tests run on one torch thread: the problems here are small, and on a 2-core
machine more threads only contend with each other.
"""
from __future__ import annotations

import importlib.util

import pytest
import torch

torch.set_num_threads(1)

# Projection backends the solver-generic tests run against. The batched backend
# is added as soon as its module exists.
SOLVERS = ["cvxpylayers"]
if importlib.util.find_spec("safe_torchrl.safety.solvers.batched") is not None:
    SOLVERS.append("batched")

N_AGENTS = 3
MARGIN = 0.33
RADIUS = 0.15


@pytest.fixture(scope="session")
def constraint():
    from safe_torchrl.constraints import CollisionAvoidance

    return CollisionAvoidance(N_AGENTS, MARGIN, agent_radius=RADIUS)


@pytest.fixture(scope="session")
def random_transitions():
    """D from a uniform-random policy: 64 episodes x 30 transitions of the 3-agent env."""
    from safe_torchrl.envs import make_env
    from safe_torchrl.safety.data import collect_random_transitions

    torch.manual_seed(0)
    env = make_env(32, seed=0)
    data = collect_random_transitions(env, num_episodes=64, steps_per_episode=30)
    env.close()
    return data


@pytest.fixture(scope="session")
def fitted_model(random_transitions, constraint):
    """A tiny constraint model (paper architecture) fitted on ``random_transitions``."""
    from safe_torchrl.safety.fit import fit_constraint_model

    model, report = fit_constraint_model(random_transitions, constraint, epochs=5, lr=3e-3, seed=0)
    return model, report
