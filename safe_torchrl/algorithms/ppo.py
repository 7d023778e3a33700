"""MAPPO and IPPO from TorchRL parts, with an optional Lagrangian cost (``safety=lagrangian``).

A tanh-bounded Gaussian policy per agent (``TanhNormal`` over a ``MultiAgentMLP``), a value
network per agent on the joint observation (MAPPO) or the agent's own (IPPO), TorchRL's
``ClipPPOLoss`` with GAE, and minibatch epochs over each iteration's rollout.

The safety layer is part of the environment for these learners (``SafetyTransform``): the
policy samples a, the env executes proj(a), and the batch keeps a and its log-probability, so
the ratio of the first epoch is 1. :class:`SampledActionPPOLoss` refuses a batch whose action
is not the sampled one (a ``SafetyLayer`` inside the policy, or ``StoreAppliedAction`` in a
buffer), which would bias every ratio.

The Lagrangian baseline (PPO-Lagrangian, as in MAPPO-L): a per-agent step cost, a cost value
network with its own GAE, advantages ``(A_r - lambda A_c) / (1 + lambda)``, and the multiplier
by dual ascent, ``lambda <- max(0, lambda + lambda_lr (J_c - budget))``, with ``J_c`` the
iteration's cost per episode and agent.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.modules import MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators
from torchrl.objectives.value import GAE

from safe_torchrl import keys
from safe_torchrl.algorithms import Learner, LearnerSpec, Update
from safe_torchrl.algorithms.common import (GuardedSteps, LossSums, check_network_settings, check_no_ou_noise,
                                            make_policy)
from safe_torchrl.config import AlgoConfig, check_value
from safe_torchrl.envs import per_agent_flags
from safe_torchrl.metrics import collected_steps
from safe_torchrl.safety.layer import APPLIED_ACTION


STATE_VALUE = (keys.AGENTS, "state_value")
LOG_PROB = (keys.AGENTS, "action_log_prob")  # where ProbabilisticActor writes the sample's log-probability
COST = (keys.AGENTS, "cost")
COST_VALUE = (keys.AGENTS, "cost_value")
COST_ADVANTAGE = (keys.AGENTS, "cost_advantage")
COST_VALUE_TARGET = (keys.AGENTS, "cost_value_target")
# Which learners have a centralized value network (on the joint observation).
CENTRALIZED_CRITIC = {"mappo": True, "ippo": False}


@dataclass
class PPOConfig(AlgoConfig):
    """On-policy PPO for a team: ``epochs`` passes over each iteration's rollout in minibatches."""

    share_params: bool = True  # one policy network (and one value network) for every agent, BenchMARL's default
    actor_hidden: list[int] = field(default_factory=lambda: [64, 64])  # hidden widths of the policy network
    critic_hidden: list[int] = field(default_factory=lambda: [64, 64])  # hidden widths of the value network
    actor_lr: float = 1e-3  # Adam learning rate of the policy
    critic_lr: float = 1e-3  # Adam learning rate of the value network(s)
    gamma: float = 0.99  # discount factor
    lmbda: float = 0.95  # GAE's lambda
    clip_epsilon: float = 0.2  # PPO's ratio clip
    entropy_coeff: float = 1e-3  # weight of the entropy bonus
    normalize_advantage: bool = True  # standardize each agent's advantage in every minibatch
    epochs: int = 20  # passes over each iteration's rollout
    minibatch_size: int = 3000  # env steps (of every agent) per gradient step; a smaller rollout is one minibatch
    # the policy's, the value network's and the cost value network's gradients, each network clipped alone
    max_grad_norm: Optional[float] = 1.0
    # Not used: an on-policy learner explores by sampling its own policy, inside the env's layer.
    noise: Optional[str] = None


@dataclass
class MAPPOConfig(PPOConfig):
    """MAPPO: each agent's value from the joint observation (centralized training)."""

    name: str = "mappo"  # the learner (safe_torchrl/algorithms/__init__.py lists them)


@dataclass
class IPPOConfig(PPOConfig):
    """IPPO: each agent's value from its own observation."""

    name: str = "ippo"  # the learner (safe_torchrl/algorithms/__init__.py lists them)


def check_config(cfg) -> None:
    """An on-policy learner's rules (``cfg`` is the whole run's config)."""
    algo, check = cfg.algo, check_value
    check_no_ou_noise(algo, "sampling its Gaussian policy, and the layer is part of the env")
    check(not cfg.safety.differentiable, "safety.differentiable", cfg.safety.differentiable,
          f"algo={algo.name} has no actor loss through the layer: the layer is part of the env and PPO's ratio "
          "uses the sampled action; set safety.differentiable=false")
    check_network_settings(algo)
    check(0 <= algo.lmbda <= 1, "algo.lmbda", algo.lmbda, "GAE's lambda must be in [0, 1]")
    check(algo.clip_epsilon > 0, "algo.clip_epsilon", algo.clip_epsilon, "the ratio clip must be > 0 (0.2)")
    check(algo.entropy_coeff >= 0, "algo.entropy_coeff", algo.entropy_coeff, "use a weight >= 0")
    check(algo.epochs >= 1, "algo.epochs", algo.epochs, "it must be >= 1")
    smallest = 2 if algo.normalize_advantage else 1
    check(algo.minibatch_size >= smallest, "algo.minibatch_size", algo.minibatch_size,
          f"it must be >= {smallest}" + (" with algo.normalize_advantage (one sample's advantage has no standard "
                                        "deviation: every update would be skipped)" if smallest == 2 else ""))


def check_sampled_actions(td: TensorDictBase) -> None:
    """Refuse a batch whose ``("agents", "action")`` is not what the policy sampled.

    A ``SafetyLayer`` inside the collection policy writes its projection there (and the raw
    action under ``("agents", "raw_action")``); ``StoreAppliedAction`` copies the executed action
    over it. Either way the log-probability beside it is the sampled action's, and every PPO
    ratio compares two different actions (measured: |log ratio| up to 20 before any update)."""
    fix = ("put the layer in the env instead, env.append_transform(SafetyTransform(layer)), and keep the "
           "sampled action in the batch (the executed one is ('next', 'agents', 'applied_action'))")
    if keys.RAW_ACTION in td.keys(True):
        raise ValueError("an on-policy loss got a batch whose ('agents', 'action') is a SafetyLayer's projection "
                         f"(the policy holds the layer), beside the sampled action's log-probability; {fix}")
    applied, intervention = ("next", *APPLIED_ACTION), ("next", *keys.INTERVENTION)
    if applied in td.keys(True) and intervention in td.keys(True):
        changed = td.get(intervention) > 1e-6
        if changed.any() and torch.equal(td.get(keys.ACTION)[changed], td.get(applied)[changed]):
            raise ValueError("an on-policy loss got a batch whose ('agents', 'action') is the executed action where "
                             "the layer changed it (StoreAppliedAction on an on-policy buffer?), beside the sampled "
                             f"action's log-probability; drop StoreAppliedAction: {fix}")


class SampledActionPPOLoss(ClipPPOLoss):
    """TorchRL's ``ClipPPOLoss``, refusing batches whose action is not the sampled one
    (:func:`check_sampled_actions`). Everything else is ClipPPOLoss's own."""

    def forward(self, tensordict: TensorDictBase):
        check_sampled_actions(tensordict)
        return super().forward(tensordict)


class StoredActionLogProb(TensorDictModuleBase):
    """Write the policy's log-probability of the action *as stored* (the float32 tanh of the sample).

    ``TanhNormal`` scores a fresh sample from its pre-tanh value, but PPO rescores the stored
    action through atanh, and a saturated action (|a| = 1 in float32) has lost that value: with
    the sampler's own log-probability, 3% of a trained MAPPO policy's agent-steps (all of them
    saturated) started the update outside the clip range, with or without the layer. Scored the
    way the loss will score it, the first-epoch ratio is 1 (|log ratio| <= 2e-6)."""

    def __init__(self, actor: ProbabilisticActor, action_key=keys.ACTION, log_prob_key=LOG_PROB):
        super().__init__()
        self.actor, self.action_key, self.log_prob_key = actor, action_key, log_prob_key
        self.in_keys, self.out_keys = list(actor.in_keys) + [action_key], [log_prob_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        dist = self.actor.get_dist(tensordict.clone(False))
        return tensordict.set(self.log_prob_key, dist.log_prob(tensordict.get(self.action_key)))


def make_value(n_agents: int, obs_dim: int, hidden: list[int], share_params: bool, centralized: bool,
               out_key=STATE_VALUE, device="cpu") -> TensorDictModule:
    """Each agent's value, from the joint observation (``centralized``) or its own."""
    net = MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=1, n_agents=n_agents, centralized=centralized,
                        share_params=share_params, device=device, num_cells=list(hidden), activation_class=nn.Tanh)
    return TensorDictModule(net, in_keys=[keys.OBSERVATION], out_keys=[out_key])


class PPOLearner(Learner):
    """On-policy: GAE on the iteration's rollout, then ``algo.epochs`` passes of ClipPPOLoss over
    it in shuffled minibatches; with ``spec.cost``, the Lagrangian cost and multiplier too."""

    on_policy = True

    def __init__(self, algo, spec: LearnerSpec):
        n, obs, act = spec.n_agents, spec.observation_dim, spec.action_dim
        centralized = CENTRALIZED_CRITIC[str(algo.name)]
        actor = make_policy(n, obs, act, algo.actor_hidden, algo.share_params, spec.device)
        critic = make_value(n, obs, algo.critic_hidden, algo.share_params, centralized, device=spec.device)
        super().__init__(actor, critic)
        self.algo, self.spec = algo, spec
        self.loss = SampledActionPPOLoss(actor, critic, clip_epsilon=algo.clip_epsilon,
                                         entropy_coeff=algo.entropy_coeff,
                                         normalize_advantage=algo.normalize_advantage,
                                         normalize_advantage_exclude_dims=(-2,))  # each agent's advantage alone
        self.loss.set_keys(reward=keys.REWARD, action=keys.ACTION, value=STATE_VALUE, done=keys.DONE,
                           terminated=keys.TERMINATED)
        self.loss.make_value_estimator(ValueEstimators.GAE, gamma=algo.gamma, lmbda=algo.lmbda)
        self._networks = [list(actor.parameters()), list(critic.parameters())]  # each clipped alone
        self.cost_critic = None
        if spec.cost is not None:
            self.cost_critic = make_value(n, obs, algo.critic_hidden, algo.share_params, centralized,
                                          out_key=COST_VALUE, device=spec.device)
            self.cost_estimator = GAE(gamma=algo.gamma, lmbda=algo.lmbda, value_network=self.cost_critic)
            self.cost_estimator.set_keys(reward=COST, value=COST_VALUE, advantage=COST_ADVANTAGE,
                                         value_target=COST_VALUE_TARGET, done=keys.DONE, terminated=keys.TERMINATED)
            self._networks.append(list(self.cost_critic.parameters()))
        self.multiplier = float(spec.lambda_init)
        self.steps = GuardedSteps(spec.device)
        self.actor_optim = self.steps.adam(self._networks[0], algo.actor_lr)
        self.critic_optim = self.steps.adam([p for params in self._networks[1:] for p in params], algo.critic_lr)

    def collection_policy(self, layer):
        if layer is not None:
            raise ValueError(f"{self.algo.name}: the safety layer must be part of the env for an on-policy learner "
                             "(env.append_transform(SafetyTransform(layer))), not a module of its policy")
        return TensorDictSequential(self.actor, StoredActionLogProb(self.actor))

    def update(self, batch: TensorDictBase, iteration: int) -> Update:
        algo = self.algo
        batch = per_agent_flags(batch.clone(False))
        check_sampled_actions(batch)
        logs: dict[str, float] = {}
        with torch.no_grad():
            self.loss.value_estimator(batch, params=self.loss.critic_network_params,
                                      target_params=self.loss.target_critic_network_params)
            if self.cost_critic is not None:
                logs.update(self._lagrangian(batch))
        flat = collected_steps(batch).reshape(-1)  # GAE ran on whole rows; only the kept steps train
        sums = LossSums(("loss_objective", "loss_critic", "loss_entropy", "clip_fraction", "kl_approx"), flat.device)
        with torch.no_grad():  # the ratio before any step: 1 (log 0) when the batch holds the sampled actions
            first = flat[: algo.minibatch_size]
            log_ratio = self.actor.get_dist(first.clone(False)).log_prob(first.get(keys.ACTION)) \
                - first.get(self.loss.tensor_keys.sample_log_prob)
            logs["ppo_first_log_ratio_max"] = float(log_ratio.abs().max())
            outside = (log_ratio.exp() - 1).abs() > algo.clip_epsilon
            logs["ppo_first_outside_clip"] = float(outside.float().mean())  # share of agent-steps
        for _ in range(algo.epochs):
            order = torch.randperm(flat.shape[0], device=flat.device)
            bounds = [*range(0, flat.shape[0], algo.minibatch_size), flat.shape[0]]
            if len(bounds) > 2 and bounds[-1] - bounds[-2] == 1:  # a 1-sample remainder joins the minibatch before
                del bounds[-2]
            for start, end in zip(bounds, bounds[1:]):
                sample = flat[order[start:end]]
                out = self.loss(sample)
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                if self.cost_critic is not None:
                    cost_value = self.cost_critic(sample.select(keys.OBSERVATION).clone()).get(COST_VALUE)
                    total = total + (cost_value - sample.get(COST_VALUE_TARGET)).pow(2).mean()
                ok = self.steps.check(total)
                if ok is False:
                    continue
                self.actor_optim.zero_grad(set_to_none=True)
                self.critic_optim.zero_grad(set_to_none=True)
                total.backward()
                if algo.max_grad_norm:
                    for params in self._networks:
                        torch.nn.utils.clip_grad_norm_(params, algo.max_grad_norm)
                self.steps.step(ok, (self.actor_optim, self.critic_optim))
                sums.add({name: out[name].detach().mean() for name in sums.sums}, ok)
        done, skipped = self.steps.counts()
        logs.update(sums.means(done))
        return Update(logs, skipped, done)

    def _lagrangian(self, batch: TensorDictBase) -> dict[str, float]:
        """The cost's GAE, the multiplier's dual-ascent step on this iteration's episode cost,
        and the advantage PPO maximizes, ``(A_r - lambda A_c) / (1 + lambda)``."""
        spec = self.spec
        cost = spec.cost(batch)  # [E, T, N, 1]
        batch.set(("next", *COST), cost)
        self.cost_estimator(batch)
        kept = collected_steps(batch).get(("next", *COST))
        episode_cost = float(kept.mean()) * spec.episode_steps  # per agent, over an env.max_steps episode
        self.multiplier = max(0.0, self.multiplier + spec.lambda_lr * (episode_cost - spec.cost_budget))
        lam = self.multiplier
        advantage = self.loss.tensor_keys.advantage
        batch.set(advantage, (batch.get(advantage) - lam * batch.get(COST_ADVANTAGE)) / (1.0 + lam))
        return {"lagrangian/lambda": lam, "lagrangian/cost": episode_cost}

    def state_dict(self) -> dict:
        modules = {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                   "lagrangian": {"lambda": torch.tensor(self.multiplier, dtype=torch.float64)}}
        if self.cost_critic is not None:
            modules["cost_critic"] = self.cost_critic.state_dict()
        return {"modules": modules, "buffer": {},
                "optimizers": {"actor": self.actor_optim.state_dict(), "critic": self.critic_optim.state_dict()}}

    def load_state_dict(self, state: dict) -> None:
        modules = state["modules"]
        self.actor.load_state_dict(modules["actor"])
        self.critic.load_state_dict(modules["critic"])
        if self.cost_critic is not None:
            self.cost_critic.load_state_dict(modules["cost_critic"])
        self.multiplier = float(modules["lagrangian"]["lambda"])
        self.actor_optim.load_state_dict(state["optimizers"]["actor"])
        self.critic_optim.load_state_dict(state["optimizers"]["critic"])


def build_learner(algo, spec: LearnerSpec) -> PPOLearner:
    """MAPPO's or IPPO's learner (``algo.name``) from the ``algo`` config group."""
    return PPOLearner(algo, spec)
