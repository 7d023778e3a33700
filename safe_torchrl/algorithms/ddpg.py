"""What MADDPG and IDDPG share: deterministic actors with the authors' OU exploration, a replay
buffer of executed transitions, and a ``DDPGLoss`` stepped by one optimizer per network with
``SoftUpdate`` targets. Each algorithm module supplies the critics and the loss."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.objectives import DDPGLoss, SoftUpdate

from safe_torchrl.algorithms import Learner, LearnerSpec, Update
from safe_torchrl.algorithms.common import (GuardedSteps, LossSums, check_network_settings, check_replay_settings,
                                            clip_grad_norm_per_agent, executed_transitions, make_replay_buffer)
from safe_torchrl.config import AlgoConfig, NoisePlacement, as_str, check_value
from safe_torchrl.exploration import OrnsteinUhlenbeckNoise

log = logging.getLogger(__name__)


@dataclass
class DDPGConfig(AlgoConfig):
    """A DDPG-shaped learner with the values of the authors' code (docs/PAPER.md)."""

    actor_hidden: list[int] = field(default_factory=lambda: [100, 100])  # hidden widths of each agent's actor
    critic_hidden: list[int] = field(default_factory=lambda: [500, 500])  # hidden widths of each agent's critic
    actor_lr: float = 1e-4  # Adam learning rate of the actors
    critic_lr: float = 1e-3  # Adam learning rate of the critics
    gamma: float = 0.99  # discount factor
    tau: float = 0.01  # soft target-update rate
    batch_size: int = 128  # replay minibatch size
    buffer_size: int = 30000  # replay buffer capacity (transitions)
    updates_per_iteration: int = 50  # gradient steps after each iteration's collection
    ou_theta: float = 0.15  # Ornstein-Uhlenbeck mean reversion of the exploration noise
    ou_sigma_init: float = 0.7  # noise scale at the first iteration (annealed linearly)
    ou_sigma_end: float = 0.05  # noise scale at the last iteration
    max_grad_norm: Optional[float] = None  # per agent and per critic
    noise: NoisePlacement = NoisePlacement.before_layer  # the exploration noise before or after the safety layer
    # the TD target's action pi'(x') through the safety layer: the action the run executes at x', on
    # which the critic learns (false: the raw pi'(x'), as the authors' code and TorchRL's DDPGLoss)
    target_projection: bool = False


class ProjectedTarget:
    """A ``DDPGLoss`` mixin: with ``target_projection`` (a safety layer, or any callable that maps
    a tensordict of observations and actions to the executed actions) the TD target bootstraps from
    Q'(x', proj(pi'(x'))) instead of Q'(x', pi'(x')).

    Why: the replay holds executed actions, so Q learns the value of the policy *behind the layer*;
    its Bellman target must take the action that policy executes at x'. The raw pi'(x') is an action
    the system does not take wherever the layer intervenes. DDPGLoss's value estimator calls the
    (target) actor on the next state only inside ``loss_value``, so a forward hook on the actor,
    held for that call, projects exactly the target's action and nothing else."""

    target_projection = None

    def set_target_projection(self, projection) -> None:
        self.__dict__["target_projection"] = projection  # not a submodule: the loss's state_dict is unchanged

    def loss_value(self, tensordict: TensorDictBase):
        if self.target_projection is None:
            return super().loss_value(tensordict)
        handle = self.actor_network.register_forward_hook(self._project_target_action)
        try:
            return super().loss_value(tensordict)
        finally:
            handle.remove()

    def _project_target_action(self, module, args, output: TensorDictBase) -> None:
        with torch.no_grad():
            self.target_projection(output)


def check_config(cfg) -> None:
    """A DDPG-shaped learner's rules (``cfg`` is the whole run's config)."""
    algo, check = cfg.algo, check_value
    check_replay_settings(cfg)
    check_network_settings(algo)
    check(0 < algo.ou_theta <= 1, "algo.ou_theta", algo.ou_theta, "the OU mean reversion must be in (0, 1]")
    check(algo.ou_sigma_init >= 0, "algo.ou_sigma_init", algo.ou_sigma_init, "it must be >= 0")
    check(0 <= algo.ou_sigma_end <= algo.ou_sigma_init, "algo.ou_sigma_end", algo.ou_sigma_end,
          f"it must be in [0, algo.ou_sigma_init={algo.ou_sigma_init}]")


class DDPGLearner(Learner):
    """Off-policy: OU exploration in the collection policy, executed transitions replayed,
    ``algo.updates_per_iteration`` steps of the loss's critic and actor parts per iteration."""

    on_policy = False

    def __init__(self, algo, spec: LearnerSpec, actor: TensorDictModule, critic: TensorDictModule, loss: DDPGLoss):
        super().__init__(actor, critic)
        self.algo, self.loss = algo, loss
        self.exploration = OrnsteinUhlenbeckNoise(theta=algo.ou_theta, sigma_init=algo.ou_sigma_init,
                                                  sigma_end=algo.ou_sigma_end, annealing_steps=spec.iterations,
                                                  device=spec.device)
        self.steps = GuardedSteps(spec.device)
        self.actor_optim = self.steps.adam(loss.actor_network_params.flatten_keys().values(), algo.actor_lr)
        self.critic_optim = self.steps.adam(loss.value_network_params.flatten_keys().values(), algo.critic_lr)
        self.target_update = SoftUpdate(loss, tau=algo.tau)
        self.buffer = make_replay_buffer(algo, spec.device)
        self.device = torch.device(spec.device)

    def collection_policy(self, layer):
        # algo.noise: ours filters the noise through the layer; the paper's Algorithm 1 adds it to the safe action.
        layers = [layer] if layer is not None else []
        after = as_str(self.algo.noise) == "after_layer"
        if after and layer is not None:
            log.warning("algo.noise=after_layer (Algorithm 1's text): the exploration noise is added to the safe "
                        "action, so the env executes unprojected actions; docs/RESULTS.md (issue 18, UI, 2000 "
                        "episodes, 3 seeds): 3108 new training collisions with soft rows, against 1.7 with the "
                        "noise before the layer (algo.noise=before_layer, the default)")
        steps = [self.actor, *layers, self.exploration] if after else [self.actor, self.exploration, *layers]
        return TensorDictSequential(*steps)

    def begin(self, iteration: int) -> None:
        self.exploration.anneal(iteration)

    def update(self, batch: TensorDictBase, iteration: int) -> Update:
        """Store the executed transitions, then ``algo.updates_per_iteration`` steps (each agent's
        gradients clipped alone, ``algo.max_grad_norm``); a non-finite loss skips its step."""
        self.buffer.extend(executed_transitions(batch))
        algo, loss = self.algo, self.loss
        sums = LossSums(("loss_actor", "loss_value"), self.device)
        for _ in range(algo.updates_per_iteration):
            sample = self.buffer.sample().to(self.device)
            loss_value, _ = loss.loss_value(sample)
            loss_actor, _ = loss.loss_actor(sample)
            ok = self.steps.check(loss_value, loss_actor)
            if ok is False:
                continue
            self.critic_optim.zero_grad(set_to_none=True)
            self.actor_optim.zero_grad(set_to_none=True)
            (loss_value + loss_actor).backward()  # disjoint parameters: the actor loss sees a detached critic
            if algo.max_grad_norm:  # each agent's actor and critic alone: one agent cannot shrink another's step
                for params in (loss.value_network_params, loss.actor_network_params):
                    clip_grad_norm_per_agent(params.flatten_keys().values(), algo.max_grad_norm)
            self.steps.step(ok, (self.critic_optim, self.actor_optim), self.target_update)
            sums.add({"loss_actor": loss_actor, "loss_value": loss_value}, ok)
        done, skipped = self.steps.counts()
        sigma = self.exploration.sigma
        self.exploration.anneal(iteration + 1)  # sigma for the next batch
        return Update({"exploration_sigma": sigma, **sums.means(done)}, skipped, done)

    def state_dict(self) -> dict:
        return {"modules": {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                            "loss": self.loss.state_dict(), "exploration": self.exploration.state_dict()},
                "optimizers": {"actor": self.actor_optim.state_dict(), "critic": self.critic_optim.state_dict()},
                "buffer": self.buffer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        modules = state["modules"]
        for name, module in (("actor", self.actor), ("critic", self.critic), ("loss", self.loss),
                             ("exploration", self.exploration)):
            module.load_state_dict(modules[name])
        self.actor_optim.load_state_dict(state["optimizers"]["actor"])
        self.critic_optim.load_state_dict(state["optimizers"]["critic"])
        self.buffer.load_state_dict(state["buffer"])
