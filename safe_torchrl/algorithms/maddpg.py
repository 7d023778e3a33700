"""MADDPG from TorchRL parts: per-agent tanh actors, per-agent centralized critics,
and TorchRL's ``DDPGLoss`` extended to MADDPG's actor update (exploration, replay and the
update loop are :class:`~safe_torchrl.algorithms.ddpg.DDPGLearner`'s).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import DDPGLoss, ValueEstimators

from safe_torchrl import keys
from safe_torchrl.algorithms import LearnerSpec
from safe_torchrl.algorithms.common import (STATE_ACTION_VALUE, actor_loss_from_critic, make_actor, own_action_only,
                                           project_each_critic)
from safe_torchrl.algorithms.ddpg import DDPGConfig, DDPGLearner, ProjectedTarget, check_config

__all__ = ["CentralizedCritics", "MADDPGConfig", "MADDPGLoss", "build_learner", "check_config", "make_critic",
           "make_loss", "own_action_only"]


@dataclass
class MADDPGConfig(DDPGConfig):
    """MADDPG with the values of the authors' code (docs/PAPER.md)."""

    name: str = "maddpg"  # the learner (safe_torchrl/algorithms/__init__.py lists them)


class CentralizedCritics(nn.Module):
    """Q_i(x, a) for every agent i on the joint observation and joint action.

    ``action`` is the joint action [*B, N, m], which every critic sees, or one
    joint action per critic [*B, N, N, m] (row i is what Q_i sees): MADDPG's
    actor update gives Q_i the agent's own policy action and the others' replay
    actions (see :class:`MADDPGLoss`).
    """

    def __init__(self, n_agents: int, obs_dim: int, action_dim: int, hidden: list[int], device="cpu"):
        super().__init__()
        self.n_agents = n_agents
        self.net = MultiAgentMLP(
            n_agent_inputs=n_agents * (obs_dim + action_dim), n_agent_outputs=1, n_agents=n_agents,
            centralized=False, share_params=False, device=device, num_cells=list(hidden),
            activation_class=nn.ReLU,
        )

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        n = self.n_agents
        joint_obs = observation.flatten(-2).unsqueeze(-2).expand(*observation.shape[:-2], n, -1)
        if action.ndim == observation.ndim:  # one joint action shared by all critics
            joint_action = action.flatten(-2).unsqueeze(-2).expand(*action.shape[:-2], n, -1)
        else:
            joint_action = action.flatten(-2)
        return self.net(torch.cat([joint_obs, joint_action], -1))


def make_critic(n_agents: int, obs_dim: int, action_dim: int, hidden: list[int], device="cpu") -> TensorDictModule:
    return TensorDictModule(
        CentralizedCritics(n_agents, obs_dim, action_dim, hidden, device),
        in_keys=[keys.OBSERVATION, keys.ACTION], out_keys=[STATE_ACTION_VALUE],
    )


class MADDPGLoss(ProjectedTarget, DDPGLoss):
    """TorchRL's ``DDPGLoss`` with MADDPG's actor update.

    ``DDPGLoss`` feeds all policy actions to the critic at once, so the gradient
    of Q_i reaches every actor. MADDPG's update for agent i differentiates Q_i
    with respect to a_i only, the other agents' actions held at their replay
    values: ``loss_actor`` is overridden to build one joint action per critic
    (:func:`own_action_only`). ``action_projection``, when given, maps those joint
    actions (with the observations) to the executed ones inside the loss, so the
    actors learn through a differentiable safety layer. The critic loss, the
    target networks and the TD(0) estimator are DDPGLoss's own; ``set_target_projection``
    projects the target's action (:class:`~safe_torchrl.algorithms.ddpg.ProjectedTarget`).

    Every key it reads is in ``tensor_keys`` (DDPGLoss's plus ``action``), so
    ``set_keys(action=..., reward=..., ...)`` configures all of them. The override uses
    DDPGLoss's public attributes only (the networks and their parameter TensorDicts).
    """

    @dataclass
    class _AcceptedKeys(DDPGLoss._AcceptedKeys):
        """DDPGLoss's keys, plus ``action``: the joint action [*B, N, m] the critics read and the actors write."""

        action: NestedKey = keys.ACTION

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, value_network: TensorDictModule, *,
                 action_projection: Callable[[TensorDictBase], TensorDictBase] | None = None, **kwargs):
        super().__init__(actor_network, value_network, **kwargs)
        self.action_projection = action_projection

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        action_key = self.tensor_keys.action
        critic_only = [k for k in self.value_network.in_keys if k != action_key and k not in self.actor_network.in_keys]
        td_copy = tensordict.select(*self.actor_network.in_keys, *critic_only, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network):
            td_copy = self.actor_network(td_copy)
        joint = own_action_only(td_copy.get(action_key), tensordict.get(action_key))
        if self.action_projection is not None:
            joint = project_each_critic(self.action_projection, td_copy, joint, self.actor_network.in_keys[0],
                                        action_key)
        td_copy.set(action_key, joint)
        return actor_loss_from_critic(self, td_copy)


def make_loss(actor: TensorDictModule, critic: TensorDictModule, *, gamma: float,
              action_projection=None, target_projection=None) -> MADDPGLoss:
    loss = MADDPGLoss(actor, critic, delay_actor=True, delay_value=True, action_projection=action_projection)
    loss.set_target_projection(target_projection)
    loss.set_keys(state_action_value=STATE_ACTION_VALUE, reward=keys.REWARD, done=keys.DONE,
                  terminated=keys.TERMINATED)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return loss


def build_learner(algo, spec: LearnerSpec) -> DDPGLearner:
    """MADDPG's learner from the ``algo`` config group."""
    n, obs, act = spec.n_agents, spec.observation_dim, spec.action_dim
    actor = make_actor(n, obs, act, algo.actor_hidden, spec.device)
    critic = make_critic(n, obs, act, algo.critic_hidden, spec.device)
    loss = make_loss(actor, critic, gamma=algo.gamma, action_projection=spec.action_projection,
                     target_projection=spec.target_projection)
    return DDPGLearner(algo, spec, actor, critic, loss)
