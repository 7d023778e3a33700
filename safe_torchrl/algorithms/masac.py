"""Multi-agent SAC (MASAC) from TorchRL parts: each agent's tanh-Gaussian policy on its own
observation, twin centralized critics Q_i(x, a) per agent on the joint observation and joint
action (MADDPG's critics, two of them), a learned temperature, and TorchRL's ``SACLoss``.

Off-policy through the replay path, as MADDPG: the layer is a module of the collection policy
(after the policy's sample), and the buffer stores the executed action, so the critics learn
what ran. The policy explores by sampling itself; the test phase runs its mode.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from safe_torchrl import keys
from safe_torchrl.algorithms import Learner, LearnerSpec, Update
from safe_torchrl.algorithms.common import (STATE_ACTION_VALUE, GuardedSteps, LossSums, check_network_settings,
                                            check_no_ou_noise, check_replay_settings, clip_grad_norm_per_agent,
                                            executed_transitions, make_policy, make_replay_buffer)
from safe_torchrl.algorithms.maddpg import make_critic
from safe_torchrl.config import AlgoConfig, check_value


@dataclass
class MASACConfig(AlgoConfig):
    """MASAC on MADDPG's schedule (replay buffer, updates per iteration, target rate)."""

    name: str = "masac"  # the learner (safe_torchrl/algorithms/__init__.py lists them)
    actor_hidden: list[int] = field(default_factory=lambda: [100, 100])  # hidden widths of each agent's policy
    critic_hidden: list[int] = field(default_factory=lambda: [256, 256])  # hidden widths of each twin critic
    actor_lr: float = 3e-4  # Adam learning rate of the policies
    critic_lr: float = 1e-3  # Adam learning rate of the critics
    alpha_lr: float = 3e-4  # Adam learning rate of the (log) temperature
    alpha_init: float = 0.2  # the temperature's start value
    gamma: float = 0.99  # discount factor
    tau: float = 0.01  # soft target-update rate
    batch_size: int = 128  # replay minibatch size
    buffer_size: int = 30000  # replay buffer capacity (transitions)
    updates_per_iteration: int = 50  # gradient steps after each iteration's collection
    max_grad_norm: Optional[float] = None  # each agent's policy and each twin critic clipped alone
    # Not used: SAC explores by sampling its own policy.
    noise: Optional[str] = None


def check_config(cfg) -> None:
    algo, check = cfg.algo, check_value
    check_replay_settings(cfg)
    check_network_settings(algo, ("actor_lr", "critic_lr", "alpha_lr"))
    check_no_ou_noise(algo, "sampling its own policy")
    check(not cfg.safety.differentiable, "safety.differentiable", cfg.safety.differentiable,
          "SAC's actor loss scores the sampled action with its log-probability, and a projected action has no "
          "density under the policy; set safety.differentiable=false (maddpg and iddpg support it)")
    check(algo.alpha_init > 0, "algo.alpha_init", algo.alpha_init, "the temperature must start > 0")


class MASACLearner(Learner):
    """``algo.updates_per_iteration`` steps of SACLoss's actor, twin-critic and temperature parts
    per iteration, from replayed executed transitions; SoftUpdate targets."""

    on_policy = False

    def __init__(self, algo, spec: LearnerSpec):
        n, obs, act = spec.n_agents, spec.observation_dim, spec.action_dim
        actor = make_policy(n, obs, act, algo.actor_hidden, share_params=False, device=spec.device,
                            activation=torch.nn.ReLU)
        critic = make_critic(n, obs, act, algo.critic_hidden, spec.device)
        super().__init__(actor, critic)
        self.algo, self.device = algo, torch.device(spec.device)
        # the entropy target per agent (SAC's -dim(a)): each agent's log-probability is one term
        self.loss = SACLoss(actor, critic, num_qvalue_nets=2, loss_function="l2", alpha_init=algo.alpha_init,
                            target_entropy=-float(act), delay_qvalue=True)
        self.loss.set_keys(state_action_value=STATE_ACTION_VALUE, action=keys.ACTION, reward=keys.REWARD,
                           done=keys.DONE, terminated=keys.TERMINATED, log_prob=(keys.AGENTS, "action_log_prob"))
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)
        # SACLoss keeps the twin critics' parameters (both copies, stacked) apart from ``critic``: they
        # are what critic.pt and the checkpoint save
        self.critic = self.loss.qvalue_network_params
        self.steps = GuardedSteps(spec.device)
        self.actor_optim = self.steps.adam(self.loss.actor_network_params.flatten_keys().values(), algo.actor_lr)
        self.critic_optim = self.steps.adam(self.loss.qvalue_network_params.flatten_keys().values(), algo.critic_lr)
        self.alpha_optim = self.steps.adam([self.loss.log_alpha], algo.alpha_lr)
        self.target_update = SoftUpdate(self.loss, tau=algo.tau)
        self.buffer = make_replay_buffer(algo, spec.device)

    def collection_policy(self, layer: TensorDictModule | None):
        return TensorDictSequential(self.actor, *([layer] if layer is not None else []))

    def update(self, batch: TensorDictBase, iteration: int) -> Update:
        self.buffer.extend(executed_transitions(batch))
        algo = self.algo
        sums = LossSums(("loss_actor", "loss_qvalue", "loss_alpha", "alpha"), self.device)
        for _ in range(algo.updates_per_iteration):
            out = self.loss(self.buffer.sample().to(self.device))
            total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            ok = self.steps.check(total)
            if ok is False:
                continue
            optims = (self.actor_optim, self.critic_optim, self.alpha_optim)
            for optim in optims:
                optim.zero_grad(set_to_none=True)
            total.backward()
            if algo.max_grad_norm:  # the policies' leading dim is the agent's, the critics' the twin's
                for params in (self.loss.actor_network_params, self.loss.qvalue_network_params):
                    clip_grad_norm_per_agent(params.flatten_keys().values(), algo.max_grad_norm)
            self.steps.step(ok, optims, self.target_update)
            sums.add(out, ok)
        done, skipped = self.steps.counts()
        return Update(sums.means(done), skipped, done)

    def state_dict(self) -> dict:
        return {"modules": {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                            "loss": self.loss.state_dict()},
                "optimizers": {"actor": self.actor_optim.state_dict(), "critic": self.critic_optim.state_dict(),
                               "alpha": self.alpha_optim.state_dict()},
                "buffer": self.buffer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["modules"]["actor"])
        self.critic.load_state_dict(state["modules"]["critic"])
        self.loss.load_state_dict(state["modules"]["loss"])
        for name, optim in (("actor", self.actor_optim), ("critic", self.critic_optim), ("alpha", self.alpha_optim)):
            optim.load_state_dict(state["optimizers"][name])
        self.buffer.load_state_dict(state["buffer"])


def build_learner(algo, spec: LearnerSpec) -> MASACLearner:
    return MASACLearner(algo, spec)
