"""The algorithm seam: one registry of learners, and the interface each one implements.

A learner owns its update. It builds its networks, losses and optimizers, says which data
it learns from (:attr:`Learner.on_policy`: the iteration's rollout, with the safety layer
inside the env; or a replay buffer of executed transitions, with the layer in the
collection policy), does its own update (targets, clipping, schedules, what it logs) and
saves and restores its own state. The trainer (:mod:`safe_torchrl.trainer`) only collects,
hands each iteration's batch to :meth:`Learner.update`, tests, logs and checkpoints: it has
no algorithm-specific line.

To add an algorithm ``foo``:

1. write its module, with a config dataclass (a subclass of
   :class:`~safe_torchrl.config.AlgoConfig`: every key it reads, typed, with a comment) and
   ``build_learner(algo, spec) -> Learner``; optionally ``check_config(cfg)``, which raises
   ``ValueError`` (``safe_torchrl.config.config_error``) for bad values, before any compute;
2. add one line to :data:`ALGORITHMS`: ``"foo": Algorithm("my_package.foo", "FOO", "FooConfig")``;
3. add ``conf/algo/foo.yaml``: ``defaults: [foo_schema, _self_]``, ``name: foo`` and its values.

Then ``python train.py algo=foo`` trains, checkpoints, resumes, evaluates and reports it.
"""
from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field
from typing import Callable

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn


@dataclass(frozen=True)
class Algorithm:
    """A registry entry: the module that builds the learner, its name in tables, its config class."""

    module: str  # has ``build_learner(algo, spec)`` (and optionally ``check_config(cfg)``)
    display_name: str  # what run titles, the progress bar and report tables call it
    config: str  # the name of its config dataclass in ``module``


ALGORITHMS: dict[str, Algorithm] = {
    "maddpg": Algorithm("safe_torchrl.algorithms.maddpg", "MADDPG", "MADDPGConfig"),
    "iddpg": Algorithm("safe_torchrl.algorithms.iddpg", "IDDPG", "IDDPGConfig"),
    "mappo": Algorithm("safe_torchrl.algorithms.ppo", "MAPPO", "MAPPOConfig"),
    "ippo": Algorithm("safe_torchrl.algorithms.ppo", "IPPO", "IPPOConfig"),
    "masac": Algorithm("safe_torchrl.algorithms.masac", "MASAC", "MASACConfig"),
}


def algorithm(name: str) -> Algorithm:
    name = str(getattr(name, "value", name))
    if name not in ALGORITHMS:
        raise ValueError(f"config: algo.name={name!r} is invalid: choose one of {sorted(ALGORITHMS)} "
                         "(algo=<name> picks conf/algo/<name>.yaml)")
    return ALGORITHMS[name]


def display_name(name: str) -> str:
    """What tables call algorithm ``name`` (the name itself if it is not registered)."""
    entry = ALGORITHMS.get(str(name))
    return entry.display_name if entry else str(name)


def algorithm_module(name: str):
    return importlib.import_module(algorithm(name).module)


def config_class(name: str) -> type:
    """The config dataclass of algorithm ``name`` (what ``conf/algo/<name>.yaml`` is typed by)."""
    return getattr(algorithm_module(name), algorithm(name).config)


@dataclass
class LearnerSpec:
    """What a learner is told about the run it serves.

    ``cost`` is set for ``safety=lagrangian`` only: a function from a collected batch [E, T] to
    each agent's per-step constraint cost ``[E, T, N, 1]``, with ``cost_budget`` (expected cost
    per episode and agent), ``lambda_init`` and ``lambda_lr`` of the multiplier."""

    n_agents: int
    observation_dim: int
    action_dim: int
    device: object
    iterations: int  # training iterations (schedules span them)
    frames_per_batch: int  # env steps (of all envs) collected per iteration
    episode_steps: int  # steps of a full episode (env.max_steps)
    action_projection: Callable[[TensorDictBase], TensorDictBase] | None = None  # differentiable layer, if any
    # the layer for the TD target's action (algo.target_projection of MADDPG and IDDPG), if any
    target_projection: Callable[[TensorDictBase], TensorDictBase] | None = None
    cost: Callable[[TensorDictBase], object] | None = None
    cost_budget: float = 0.0
    lambda_init: float = 0.0
    lambda_lr: float = 0.0


@dataclass
class Update:
    """One iteration's update: the scalars to log (as ``train/<name>``), how many gradient steps
    were skipped for a non-finite loss (counted in the run's faults) and how many were taken."""

    logs: dict[str, float] = field(default_factory=dict)
    nonfinite: int = 0
    steps: int = 0


class Learner(abc.ABC):
    """What an algorithm adds to a run.

    ``actor``: the deployed policy, ``("agents", "observation")`` -> ``("agents", "action")`` in
    [-1, 1] (deterministic under ``ExplorationType.DETERMINISTIC``: the test phase and
    ``evaluate`` run it so); ``critic``: the value networks (saved as ``critic.pt``).
    """

    #: True: the learner trains on the iteration's own rollout, and the safety layer must be
    #: part of the env (the policy's sampled action and log-prob stay in the batch); False: it
    #: learns from replayed executed transitions, and the layer is a module of the collection policy.
    on_policy: bool = False

    def __init__(self, actor: TensorDictModule, critic: nn.Module):
        self.actor, self.critic = actor, critic

    @abc.abstractmethod
    def collection_policy(self, layer: TensorDictModule | None) -> TensorDictModule:
        """What the collector runs: the actor with its exploration, and ``layer`` (off-policy
        learners only; on-policy learners get None, the layer being in the env)."""

    def begin(self, iteration: int) -> None:
        """Called once before the first collected iteration (``iteration`` > 0 on a resume):
        set schedules to that point."""

    @abc.abstractmethod
    def update(self, batch: TensorDictBase, iteration: int) -> Update:
        """Learn from iteration ``iteration``'s collected batch [E, T] (executed actions under
        ``("next", "agents", "info", "executed_action")``), then step schedules for the next one."""

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """Everything the rest of training depends on: ``{"modules": {...}, "optimizers": {...},
        "buffer": {...}}`` (``modules`` holds at least ``actor`` and ``critic``)."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s output exactly."""


def build_learner(algo, spec: LearnerSpec) -> Learner:
    """The learner ``algo.name`` names, built from the ``algo`` config group."""
    return algorithm_module(algo.name).build_learner(algo, spec)


def check_config(cfg) -> None:
    """The chosen algorithm's own config rules (its module's ``check_config``, if any)."""
    check = getattr(algorithm_module(cfg.algo.name), "check_config", None)
    if check is not None:
        check(cfg)
