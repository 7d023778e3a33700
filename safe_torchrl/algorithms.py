"""The algorithm seam: what is specific to a learner, behind one function.

An algorithm is a module with ``build_learner(algo, n_agents, obs_dim, action_dim, device,
action_projection) -> Learner`` (``algo`` is the config's ``algo`` group). Everything else a
run is made of (the env, the collector, the replay buffer of executed transitions, the safety
layer, the exploration noise, the update loop with its optimizers, target updates and
per-agent clipping, metrics, checkpoints, the test phase) is shared by every algorithm
(:mod:`safe_torchrl.trainer`). ``algo=<name>`` picks one (``conf/algo/<name>.yaml``).

A learner is DDPG-shaped: decentralized deterministic actors, critics, and a TorchRL
``DDPGLoss`` (or a subclass) whose ``loss_value`` and ``loss_actor`` the trainer steps with
one optimizer each, and whose target networks ``SoftUpdate`` tracks.

To add an algorithm: write its module (``build_learner``), add it to ``ALGORITHMS``, add
``conf/algo/<name>.yaml`` (``name: <name>`` and its values), and test it as
``tests/test_algorithms.py`` tests the two here.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import DDPGLoss

# name -> the module that builds it
ALGORITHMS = {"maddpg": "safe_torchrl.maddpg", "iddpg": "safe_torchrl.iddpg"}
# what a run's tables call it
DISPLAY_NAMES = {"maddpg": "MADDPG", "iddpg": "IDDPG"}


@dataclass
class Learner:
    """What an algorithm adds to a run: the actors (``("agents", "observation")`` ->
    ``("agents", "action")``, in [-1, 1]), the critics, and the loss that trains both."""

    actor: TensorDictModule
    critic: TensorDictModule
    loss: DDPGLoss


def build_learner(algo, n_agents: int, obs_dim: int, action_dim: int, device,
                  action_projection: Callable[[TensorDictBase], TensorDictBase] | None = None) -> Learner:
    """The learner ``algo.name`` names, built from the ``algo`` config group."""
    name = str(getattr(algo.name, "value", algo.name))
    if name not in ALGORITHMS:
        raise ValueError(f"config: algo.name={name!r} is invalid: choose one of {sorted(ALGORITHMS)}")
    module = importlib.import_module(ALGORITHMS[name])
    return module.build_learner(algo, n_agents, obs_dim, action_dim, device, action_projection)
