"""From a validated config to the project's parts: one builder for everything a run is made of.

The one place that knows both the config layout and the library's constructors, so the
trainer, ``evaluate``, ``diagnose``, the benchmarks and users' scripts build things the same
way. :func:`build_parts` returns a run's :class:`Parts`; the smaller builders are its pieces.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs import EnvBase, InitTracker
from torchrl.objectives import SoftUpdate

from safe_torchrl import keys
from safe_torchrl.algorithms import Learner, build_learner
from safe_torchrl.checkpoint import EnvSnapshot
from safe_torchrl.config import as_str
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs import make_env
from safe_torchrl.envs.navigation import make_env_kwargs
from safe_torchrl.exploration import OrnsteinUhlenbeckNoise
from safe_torchrl.fitting import FittedModel, constraint_model, constraint_model_config, fit_agents
from safe_torchrl.safety.layer import SafetyLayer

__all__ = ["Parts", "Safety", "build_constraint", "build_env", "build_parts", "build_safety", "build_safety_layer",
           "constraint_model", "constraint_model_config", "fit_agents"]

log = logging.getLogger(__name__)


def build_env(cfg: DictConfig, *, num_envs: int, seed: int, device: str = "cpu"):
    return make_env(num_envs, max_steps=cfg.env.max_steps, device=device, seed=seed, **make_env_kwargs(cfg.env))


def build_constraint(cfg: DictConfig) -> CollisionAvoidance:
    """The run's constraint set (with its neighbour rows, if any)."""
    n = cfg.safety.get("neighbours", None)
    return CollisionAvoidance(cfg.env.n_agents, cfg.safety.margin, agent_radius=cfg.env.agent_radius,
                              neighbours_k=n.k if n else None, neighbours_radius=n.radius if n else None,
                              unordered=bool(n.unordered) if n else False)


def build_safety_layer(cfg: DictConfig, model, *, differentiable: bool = False) -> SafetyLayer:
    s = cfg.safety
    return SafetyLayer(model, build_constraint(cfg), soft=as_str(s.strategy) == "soft",
                       rho=s.rho, solver=as_str(s.solver), decay=s.decay,
                       disturbance=float(cfg.env.disturbance) if s.robust else 0.0, error_margin=s.error_margin,
                       differentiable=differentiable, on_infeasible=as_str(s.infeasible))


@dataclass
class Safety:
    """The safety part of a run: the fitted model, the collector's layer and (with
    ``safety.differentiable``) the actor loss's differentiable twin; all None without a layer."""

    fitted: FittedModel | None = None
    layer: SafetyLayer | None = None
    projection: SafetyLayer | None = None


def build_safety(cfg: DictConfig, device) -> Safety:
    """The fitted constraint model (cache or fit) and the layers built on it (nothing for ``safety=none``)."""
    if as_str(cfg.safety.strategy) == "none":
        return Safety()
    fitted = constraint_model(cfg)
    model = fitted.model.to(device)
    log.info("constraint model %s (%s)", fitted.path, "reused" if fitted.reused else "fitted")
    projection = build_safety_layer(cfg, model, differentiable=True) if cfg.safety.differentiable else None
    return Safety(fitted, build_safety_layer(cfg, model), projection)


@dataclass
class Parts:
    """Everything a training run is made of, wired: the trainer only runs them."""

    env: EnvBase  # the training env: the navigation env, InitTracker, then the snapshot a checkpoint reads
    snapshot: EnvSnapshot
    safety: Safety
    learner: Learner
    exploration: OrnsteinUhlenbeckNoise
    policy: TensorDictSequential  # what the collector runs: actor, noise and layer in algo.noise's order
    actor_optim: torch.optim.Optimizer
    critic_optim: torch.optim.Optimizer
    target_update: SoftUpdate
    buffer: TensorDictReplayBuffer  # executed transitions (trainer.executed_transitions)


def build_parts(cfg: DictConfig) -> Parts:
    """A run's parts from its config, drawing from the streams ``seed_everything(cfg.seed)`` set
    (the constraint model's fit or load runs on its own streams and leaves them as they were)."""
    algo, device = cfg.algo, torch.device(cfg.device)
    snapshot = EnvSnapshot()
    env = build_env(cfg, num_envs=cfg.env.num_envs, seed=cfg.seed, device=cfg.device).append_transform(
        InitTracker()).append_transform(snapshot)
    obs_dim = env.observation_spec[keys.OBSERVATION].shape[-1]
    act_dim = env.full_action_spec[keys.ACTION].shape[-1]
    safety = build_safety(cfg, device)
    learner = build_learner(algo, cfg.env.n_agents, obs_dim, act_dim, device, action_projection=safety.projection)
    exploration = OrnsteinUhlenbeckNoise(theta=algo.ou_theta, sigma_init=algo.ou_sigma_init,
                                         sigma_end=algo.ou_sigma_end,
                                         annealing_steps=math.ceil(cfg.episodes / cfg.env.num_envs), device=device)
    # algo.noise: ours filters the noise through the layer; the paper's Algorithm 1 adds it to the safe action.
    layer = [safety.layer] if safety.layer is not None else []
    steps = ([learner.actor, *layer, exploration] if as_str(algo.noise) == "after_layer"
             else [learner.actor, exploration, *layer])
    loss = learner.loss
    return Parts(
        env=env, snapshot=snapshot, safety=safety, learner=learner, exploration=exploration,
        policy=TensorDictSequential(*steps),
        actor_optim=torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=algo.actor_lr),
        critic_optim=torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=algo.critic_lr),
        target_update=SoftUpdate(loss, tau=algo.tau),
        buffer=TensorDictReplayBuffer(storage=LazyTensorStorage(algo.buffer_size, device=device),
                                      sampler=RandomSampler(), batch_size=algo.batch_size))
