"""Independent DDPG (IDDPG): each agent's actor and a *local* critic Q_i(o_i, a_i).

No centralized training: agent i's critic sees its own observation and action only, so each
agent learns as if the others were part of the env. The actors are MADDPG's
(:func:`safe_torchrl.algorithms.common.make_actor`); the loss is TorchRL's ``DDPGLoss`` (each critic's
gradient reaches its own actor only, since Q_i reads a_i alone), with the same optional
differentiable safety projection as :class:`safe_torchrl.algorithms.maddpg.MADDPGLoss`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import DDPGLoss, ValueEstimators

from safe_torchrl import keys
from safe_torchrl.algorithms import LearnerSpec
from safe_torchrl.algorithms.common import (STATE_ACTION_VALUE, actor_loss_from_critic, make_actor, own_action_only,
                                           project_each_critic)
from safe_torchrl.algorithms.ddpg import DDPGConfig, DDPGLearner, ProjectedTarget, check_config

__all__ = ["IDDPGConfig", "IDDPGLoss", "LocalCritics", "build_learner", "check_config", "make_critic"]


@dataclass
class IDDPGConfig(DDPGConfig):
    """Independent DDPG: MADDPG's actors, exploration and schedule, a local critic per agent."""

    name: str = "iddpg"  # the learner (safe_torchrl/algorithms/__init__.py lists them)
    # hidden widths of each agent's local critic (it reads one observation and action, not the team's)
    critic_hidden: list[int] = field(default_factory=lambda: [128, 128])


class LocalCritics(nn.Module):
    """Q_i(o_i, a_i) for every agent i, one network each: [*B, N, d] x [*B, N, m] -> [*B, N, 1]."""

    def __init__(self, n_agents: int, obs_dim: int, action_dim: int, hidden: list[int], device="cpu"):
        super().__init__()
        self.net = MultiAgentMLP(n_agent_inputs=obs_dim + action_dim, n_agent_outputs=1, n_agents=n_agents,
                                 centralized=False, share_params=False, device=device, num_cells=list(hidden),
                                 activation_class=nn.ReLU)

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        return self.net(torch.cat([observation, action], -1))


def make_critic(n_agents: int, obs_dim: int, action_dim: int, hidden: list[int], device="cpu") -> TensorDictModule:
    return TensorDictModule(LocalCritics(n_agents, obs_dim, action_dim, hidden, device),
                            in_keys=[keys.OBSERVATION, keys.ACTION], out_keys=[STATE_ACTION_VALUE])


class IDDPGLoss(ProjectedTarget, DDPGLoss):
    """``DDPGLoss`` with an optional ``action_projection`` in the actor update: agent i's critic
    scores agent i's part of the projection of [its policy action, the others' replay actions]
    (as :class:`~safe_torchrl.algorithms.maddpg.MADDPGLoss` does), so each actor learns through
    a differentiable safety layer and only from its own critic. ``set_target_projection``
    projects the TD target's action (:class:`~safe_torchrl.algorithms.ddpg.ProjectedTarget`)."""

    def __init__(self, actor_network: TensorDictModule, value_network: TensorDictModule, *,
                 action_projection: Callable[[TensorDictBase], TensorDictBase] | None = None, **kwargs):
        super().__init__(actor_network, value_network, **kwargs)
        self.action_projection = action_projection

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        if self.action_projection is None:
            return super().loss_actor(tensordict)
        td_copy = tensordict.select(*self.actor_network.in_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network):
            td_copy = self.actor_network(td_copy)
        # As MADDPG's: agent i's own action projected with the others' replay actions, so that
        # Q_i's gradient reaches actor i only (a joint projection of every policy action couples them).
        obs_key, action_key = self.actor_network.in_keys[0], self.actor_network.out_keys[0]
        joint = own_action_only(td_copy.get(action_key), tensordict.get(action_key))
        projected = project_each_critic(self.action_projection, td_copy, joint, obs_key, action_key)
        own = torch.diagonal(projected, dim1=-3, dim2=-2).transpose(-1, -2)  # row i's agent i: [*B, N, m]
        return actor_loss_from_critic(self, td_copy.set(action_key, own))


def build_learner(algo, spec: LearnerSpec) -> DDPGLearner:
    """IDDPG's learner from the ``algo`` config group."""
    n, obs, act = spec.n_agents, spec.observation_dim, spec.action_dim
    actor = make_actor(n, obs, act, algo.actor_hidden, spec.device)
    critic = make_critic(n, obs, act, algo.critic_hidden, spec.device)
    loss = IDDPGLoss(actor, critic, delay_actor=True, delay_value=True, action_projection=spec.action_projection)
    loss.set_target_projection(spec.target_projection)
    loss.set_keys(state_action_value=STATE_ACTION_VALUE, reward=keys.REWARD, done=keys.DONE,
                  terminated=keys.TERMINATED)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)
    return DDPGLearner(algo, spec, actor, critic, loss)
