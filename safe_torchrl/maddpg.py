"""MADDPG from TorchRL parts: per-agent tanh actors, per-agent centralized critics,
and TorchRL's ``DDPGLoss`` extended to MADDPG's actor update (the exploration
noise is :mod:`safe_torchrl.exploration`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import DDPGLoss, ValueEstimators

from safe_torchrl import keys
from safe_torchrl.algorithms import Learner

STATE_ACTION_VALUE = (keys.AGENTS, "state_action_value")


def make_actor(n_agents: int, obs_dim: int, action_dim: int, hidden: list[int], device="cpu") -> TensorDictModule:
    """Decentralized deterministic actors pi_i(x_i): obs -> hidden (ReLU) -> tanh action, one net per agent."""
    mlp = MultiAgentMLP(
        n_agent_inputs=obs_dim, n_agent_outputs=action_dim, n_agents=n_agents, centralized=False,
        share_params=False, device=device, num_cells=list(hidden), activation_class=nn.ReLU,
    )
    return TensorDictModule(nn.Sequential(mlp, nn.Tanh()), in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])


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


def clip_grad_norm_per_agent(params, max_norm: float) -> Tensor:
    """Clip the gradient of each agent's network to ``max_norm`` on its own; returns the norms [N].

    ``MultiAgentMLP`` (``share_params=False``) stacks the agents' parameters along a leading
    agent dimension, so one ``clip_grad_norm_`` over them would let one agent's large gradient
    shrink every agent's step. Here agent i's norm is over slice i of every parameter, and
    only that slice is scaled (torch's rule: ``max_norm / (norm + 1e-6)``, at most 1)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(0)
    n = grads[0].shape[0]
    if any(g.ndim == 0 or g.shape[0] != n for g in grads):
        raise ValueError(f"clip_grad_norm_per_agent: every parameter needs a leading agent dimension of {n}, got "
                         f"shapes {[tuple(g.shape) for g in grads]}")
    norms = torch.stack([g.detach().reshape(n, -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.reshape(n, *([1] * (g.ndim - 1))).to(g.dtype))
    return norms


def own_action_only(own: Tensor, others: Tensor) -> Tensor:
    """One joint action per agent: row i holds agent i's ``own`` action and the
    ``others`` (detached) everywhere else. [*B, N, m] x2 -> [*B, N, N, m]."""
    n = own.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=own.device).unsqueeze(-1)  # [N(row), N, 1]
    return torch.where(eye, own.unsqueeze(-3), others.detach().unsqueeze(-3))


def actor_loss_from_critic(loss: DDPGLoss, td: TensorDictBase) -> tuple[Tensor, dict]:
    """-Q of ``td`` (observations and the actors' actions set) under ``loss``'s critic, detached
    (the critic is not trained by the actor loss), reduced as ``loss.reduction`` says."""
    with loss.value_network_params.detach().to_module(loss.value_network):
        td = loss.value_network(td)
    loss_actor = -td.get(loss.tensor_keys.state_action_value).squeeze(-1)
    if loss.reduction == "none":
        return loss_actor, {}
    return (loss_actor.sum() if loss.reduction == "sum" else loss_actor.mean()), {}


class MADDPGLoss(DDPGLoss):
    """TorchRL's ``DDPGLoss`` with MADDPG's actor update.

    ``DDPGLoss`` feeds all policy actions to the critic at once, so the gradient
    of Q_i reaches every actor. MADDPG's update for agent i differentiates Q_i
    with respect to a_i only, the other agents' actions held at their replay
    values: ``loss_actor`` is overridden to build one joint action per critic
    (:func:`own_action_only`). ``action_projection``, when given, maps those joint
    actions (with the observations) to the executed ones inside the loss, so the
    actors learn through a differentiable safety layer. The critic loss, the
    target networks and the TD(0) estimator are DDPGLoss's own.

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
            joint = self._project_rows(td_copy, joint)
        td_copy.set(action_key, joint)
        return actor_loss_from_critic(self, td_copy)

    def _project_rows(self, td: TensorDictBase, joint: Tensor) -> Tensor:
        """Pass each critic's joint action [*B, N, N, m] through ``action_projection``."""
        obs_key = self.actor_network.in_keys[0]
        observation = td.get(obs_key)  # [*B, N, d]
        rows = joint.shape[:-2].numel()
        obs_rows = observation.unsqueeze(-3).expand(*joint.shape[:-2], *observation.shape[-2:])
        flat = TensorDict({obs_key: obs_rows.reshape(rows, *observation.shape[-2:]),
                           self.tensor_keys.action: joint.reshape(rows, *joint.shape[-2:])}, batch_size=[rows])
        return self.action_projection(flat).get(self.tensor_keys.action).reshape(joint.shape)


def make_loss(actor: TensorDictModule, critic: TensorDictModule, *, gamma: float,
              action_projection=None) -> MADDPGLoss:
    loss = MADDPGLoss(actor, critic, delay_actor=True, delay_value=True, action_projection=action_projection)
    loss.set_keys(state_action_value=STATE_ACTION_VALUE, reward=keys.REWARD, done=keys.DONE,
                  terminated=keys.TERMINATED)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return loss


def build_learner(algo, n_agents: int, obs_dim: int, action_dim: int, device, action_projection=None):
    """MADDPG's :class:`~safe_torchrl.algorithms.Learner` from the ``algo`` config group."""
    actor = make_actor(n_agents, obs_dim, action_dim, algo.actor_hidden, device)
    critic = make_critic(n_agents, obs_dim, action_dim, algo.critic_hidden, device)
    return Learner(actor, critic, make_loss(actor, critic, gamma=algo.gamma, action_projection=action_projection))
