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
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase, InitTracker

from safe_torchrl import keys
from safe_torchrl.algorithms import Learner, LearnerSpec, build_learner
from safe_torchrl.checkpoint import EnvSnapshot
from safe_torchrl.collisions import ContactCounter
from safe_torchrl.config import as_str
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs.tasks import build_task_env, constraint_margins, static_rows_decay, task_geometry, team_size
from safe_torchrl.fitting import (FittedModel, constraint_model, constraint_model_config, fit_agents,
                                  shared_fit_data, static_models)
from safe_torchrl.obstacles import STATIC_KINDS, StaticConstraint
from safe_torchrl.safety.layer import SafetyLayer, SafetyTransform

__all__ = ["Parts", "Safety", "build_constraint", "build_env", "build_parts", "build_safety", "build_safety_layer",
           "constraint_model", "constraint_model_config", "fit_agents"]

log = logging.getLogger(__name__)


def build_env(cfg: DictConfig, *, num_envs: int, seed: int, device: str = "cpu"):
    """The run's task env (:func:`safe_torchrl.envs.tasks.build_task_env`)."""
    return build_task_env(cfg.env, num_envs=num_envs, seed=seed, device=device)


def build_contact_counter(cfg: DictConfig) -> ContactCounter:
    """Contacts of every kind the task has bodies for (counted whatever the layer's rows)."""
    return ContactCounter.of_world(task_geometry(cfg.env))


def constraint_kinds(cfg: DictConfig) -> list[str]:
    return [as_str(k) for k in cfg.safety.constraints]


def build_constraint(cfg: DictConfig) -> CollisionAvoidance:
    """The run's agent-agent constraint set (with its neighbour rows, if any)."""
    n = cfg.safety.get("neighbours", None)
    geometry = task_geometry(cfg.env)
    return CollisionAvoidance(team_size(cfg.env), constraint_margins_or_default(cfg),
                              agent_radius=max(geometry.radii) if as_str(cfg.env.task) == "vmas" else cfg.env.agent_radius,
                              neighbours_k=n.k if n else None, neighbours_radius=n.radius if n else None,
                              unordered=bool(n.unordered) if n else False)


def constraint_margins_or_default(cfg: DictConfig) -> float:
    """The agent-agent margin (also for a run without agent-agent rows: the Lagrangian cost and plots read it)."""
    margins = constraint_margins(cfg) if "agent_agent" in constraint_kinds(cfg) else {}
    return margins.get("agent_agent", cfg.safety.margin if cfg.safety.margin is not None else 0.0)


def build_static_constraints(cfg: DictConfig) -> list[StaticConstraint]:
    """The run's rows against obstacles and the arena, in safety.constraints' order."""
    geometry, margins = task_geometry(cfg.env), constraint_margins(cfg)
    out = []
    for kind in constraint_kinds(cfg):
        if kind in STATIC_KINDS:
            out.append(StaticConstraint(kind, geometry.n_agents, margins[kind], arena=geometry.arena,
                                        thickness=torch.tensor(geometry.segment_thickness), k=cfg.safety.obstacle_k,
                                        num_segments=geometry.num_segments))
    return out


def build_safety_layer(cfg: DictConfig, model, *, differentiable: bool = False, static=()) -> SafetyLayer:
    """The layer on the fitted agent-agent ``model`` (None: no agent-agent rows) and ``static``, the
    fitted static models in :func:`build_static_constraints`' order."""
    s = cfg.safety
    pairs = model is not None
    return SafetyLayer(model, build_constraint(cfg) if pairs else None, soft=as_str(s.strategy) == "soft",
                       rho=s.rho, solver=as_str(s.solver), decay=s.decay,
                       disturbance=float(cfg.env.disturbance) if s.robust else 0.0, error_margin=s.error_margin,
                       differentiable=differentiable, on_infeasible=as_str(s.infeasible), state_key=keys.AGENT_STATE,
                       static_error_margin=s.static_error_margin, action_box=s.action_box,
                       action_norm=task_geometry(cfg.env).action_norm, static_decay=static_rows_decay(cfg),
                       static_rows=list(zip(build_static_constraints(cfg), static)))


@dataclass
class Safety:
    """The safety part of a run: the fitted model, the collector's layer and (with
    ``safety.differentiable``) the actor loss's differentiable twin; all None without a layer."""

    fitted: FittedModel | None = None  # the agent-agent rows' model (None without agent_agent rows)
    layer: SafetyLayer | None = None
    projection: SafetyLayer | None = None
    target: SafetyLayer | None = None  # algo.target_projection: the TD target's own (its counts are not the run's)
    static: tuple = ()  # the fitted models of the obstacle and arena rows, in safety.constraints' order


def build_safety(cfg: DictConfig, device) -> Safety:
    """The fitted constraint model (cache or fit) and the layers built on it (nothing for ``safety=none``)."""
    if as_str(cfg.safety.strategy) in ("none", "lagrangian"):
        if cfg.algo.get("target_projection"):
            log.info("algo.target_projection=true: safety=%s has no layer, so the TD target takes pi'(x') as is",
                     as_str(cfg.safety.strategy))
        return Safety()
    data = shared_fit_data(cfg)  # one data set for every kind's fit
    fitted = constraint_model(cfg, data) if "agent_agent" in constraint_kinds(cfg) else None
    model = fitted.model.to(device) if fitted is not None else None
    if fitted is not None:
        log.info("constraint model %s (%s)", fitted.path, "reused" if fitted.reused else "fitted")
    static = tuple(static_models(cfg, data))
    for item in static:
        log.info("constraint model %s (%s)", item.path, "reused" if item.reused else "fitted")
    static_nets = [item.model.to(device) for item in static]
    projection = (build_safety_layer(cfg, model, differentiable=True, static=static_nets)
                  if cfg.safety.differentiable else None)
    target = build_safety_layer(cfg, model, static=static_nets) if cfg.algo.get("target_projection") else None
    return Safety(fitted, build_safety_layer(cfg, model, static=static_nets), projection, target, static)


@dataclass
class Parts:
    """Everything a training run is made of, wired: the trainer only runs them."""

    env: EnvBase  # the training env: navigation, InitTracker, [the layer, on-policy], then the snapshot a checkpoint reads
    snapshot: EnvSnapshot
    safety: Safety
    learner: Learner  # its networks, losses, optimizers, exploration and buffer
    policy: TensorDictModule  # what the collector runs (learner.collection_policy)


def build_lagrangian_cost(cfg: DictConfig):
    """safety=lagrangian's per-agent step cost [E, T, N, 1] of a batch: 1 where, after the step,
    the agent is inside a margin of ``safety.constraints`` (within ``safety.margin`` of another agent,
    within the obstacle margin of an obstacle, within the arena margin of the bounds: the set the
    layer keeps agents out of), else 0. An indicator rather than the violation's depth: the budget
    then reads as margin-violating steps per episode, the quantity the layer's rows drive to 0, on
    the same footing for every task."""
    kinds = constraint_kinds(cfg)
    margin = constraint_margins_or_default(cfg)
    static = build_static_constraints(cfg)

    def cost(batch):
        state = batch.get(("next", *keys.AGENT_STATE))
        positions = state[..., :2]  # [*B, N, 2]
        inside = torch.zeros(positions.shape[:-1], dtype=torch.bool, device=positions.device)
        if "agent_agent" in kinds:
            distance = torch.cdist(positions, positions)
            distance = distance + torch.eye(distance.shape[-1], device=distance.device) * 1e9
            inside |= distance.min(-1).values < margin
        segments = batch.get(("next", *keys.SEGMENTS), None)
        flat = state.reshape(-1, *state.shape[-2:])
        flat_segments = None if segments is None else segments.reshape(-1, *segments.shape[-2:])
        for rows in static:
            clearance = rows.clearances(flat, flat_segments)[0].min(-1).values
            inside |= (clearance < rows.margin).reshape(inside.shape)
        return inside.to(positions.dtype).unsqueeze(-1)

    return cost


def learner_spec(cfg: DictConfig, env: EnvBase, safety: Safety) -> LearnerSpec:
    """What the learner is told about the run: sizes from ``env``'s specs, the schedule's length,
    the differentiable layer (if any) and, for safety=lagrangian, the cost and its budget."""
    lagrangian = as_str(cfg.safety.strategy) == "lagrangian"
    return LearnerSpec(n_agents=team_size(cfg.env), observation_dim=env.observation_spec[keys.OBSERVATION].shape[-1],
                       action_dim=env.full_action_spec[keys.ACTION].shape[-1], device=torch.device(cfg.device),
                       iterations=math.ceil(cfg.episodes / cfg.env.num_envs),
                       frames_per_batch=cfg.env.num_envs * cfg.env.max_steps, episode_steps=cfg.env.max_steps,
                       action_projection=safety.projection, target_projection=safety.target,
                       cost=build_lagrangian_cost(cfg) if lagrangian else None,
                       cost_budget=float(cfg.safety.cost_budget), lambda_init=float(cfg.safety.lambda_init),
                       lambda_lr=float(cfg.safety.lambda_lr))


def build_actor(cfg: DictConfig) -> TensorDictModule:
    """The deployed policy of a run of ``cfg`` (untrained: load its actor.pt), sized by the env's specs."""
    env = build_env(cfg, num_envs=1, seed=cfg.seed, device=cfg.device)
    actor = build_learner(cfg.algo, learner_spec(cfg, env, Safety())).actor
    env.close()
    return actor


def build_parts(cfg: DictConfig) -> Parts:
    """A run's parts from its config, drawing from the streams ``seed_everything(cfg.seed)`` set
    (the constraint model's fit or load runs on its own streams and leaves them as they were)."""
    snapshot = EnvSnapshot()
    env = build_env(cfg, num_envs=cfg.env.num_envs, seed=cfg.seed, device=cfg.device).append_transform(InitTracker())
    safety = build_safety(cfg, torch.device(cfg.device))
    learner = build_learner(cfg.algo, learner_spec(cfg, env, safety))
    if learner.on_policy and safety.layer is not None:  # the layer is part of the env: the batch keeps what was sampled
        env = env.append_transform(SafetyTransform(safety.layer))
    env = env.append_transform(snapshot)
    policy = learner.collection_policy(None if learner.on_policy else safety.layer)
    return Parts(env=env, snapshot=snapshot, safety=safety, learner=learner, policy=policy)
