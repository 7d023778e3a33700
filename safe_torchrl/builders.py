"""From a validated config to the project's parts: env, constraint model, safety layer.

The one place that knows both the config layout and the library's constructors,
so the trainer, the benchmarks and users' scripts build things the same way.
"""
from __future__ import annotations

import logging

from omegaconf import DictConfig, OmegaConf

from safe_torchrl.config import as_str
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs import make_env
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model
from safe_torchrl.safety.layer import SafetyLayer
from safe_torchrl.safety.store import cached_constraint_model
from safe_torchrl.seeding import rng_preserved, seed_everything

log = logging.getLogger(__name__)

# Env settings that shape the dynamics the constraint model learns.
_DYNAMICS_KEYS = ("n_agents", "agent_radius", "u_multiplier", "max_speed", "goal_tolerance", "safe_separation",
                  "spawn_half_width")


def env_kwargs(env_cfg: DictConfig) -> dict:
    """make_env keyword arguments from the ``env`` group (without num_envs/device/seed/max_steps)."""
    return {
        "n_agents": env_cfg.n_agents, "init": as_str(env_cfg.init),
        "disturbance": float(env_cfg.disturbance), "agent_radius": env_cfg.agent_radius,
        "u_multiplier": env_cfg.u_multiplier, "max_speed": env_cfg.max_speed,
        "collision_penalty": env_cfg.collision_penalty, "goal_tolerance": env_cfg.goal_tolerance,
        "safe_separation": env_cfg.safe_separation, "spawn_half_width": env_cfg.spawn_half_width,
    }


def build_env(cfg: DictConfig, *, num_envs: int, seed: int, device: str = "cpu"):
    return make_env(num_envs, max_steps=cfg.env.max_steps, device=device, seed=seed, **env_kwargs(cfg.env))


def build_constraint(cfg: DictConfig) -> CollisionAvoidance:
    """The run's constraint set (with its neighbour rows, if any)."""
    n = cfg.safety.get("neighbours", None)
    return CollisionAvoidance(cfg.env.n_agents, cfg.safety.margin, agent_radius=cfg.env.agent_radius,
                              neighbours_k=n.k if n else None, neighbours_radius=n.radius if n else None,
                              unordered=bool(n.unordered) if n else False)


def fit_agents(cfg: DictConfig) -> int:
    """The team size the constraint model is fitted on (``safety.model.fit_agents``, else the run's)."""
    return cfg.safety.model.get("fit_agents") or cfg.env.n_agents


def constraint_model_config(cfg: DictConfig) -> dict:
    """Everything the fitted model depends on: the cache key."""
    model = OmegaConf.to_container(cfg.safety.model, resolve=True, enum_to_str=True)
    model.pop("cache_dir")
    env = {k: cfg.env.get(k) for k in _DYNAMICS_KEYS}
    env["n_agents"] = fit_agents(cfg)
    return {"constraint": "pairwise_distance", "env": env, "model": model}


def constraint_model(cfg: DictConfig):
    """The fitted constraint model for ``cfg``, from the cache or fitted now (safe init,
    no disturbance, uniform-random actions). Returns (model, report, path, reused)."""
    m = cfg.safety.model

    def fit():
        with rng_preserved():  # the fit's own streams (m.seed); the run's are left as they were
            seed_everything(m.seed)
            env = make_env(m.num_envs, max_steps=m.steps_per_episode, seed=m.seed,
                           **{**env_kwargs(cfg.env), "init": "safe", "disturbance": 0.0, "n_agents": fit_agents(cfg)})
            data = collect_random_transitions(env, m.episodes, m.steps_per_episode)
            env.close()
        log.info("constraint model: %d random-policy transitions collected", len(data))
        pairwise = as_str(m.get("kind", "per_pair")) == "pairwise"
        fit_constraint = CollisionAvoidance(fit_agents(cfg), cfg.safety.margin, agent_radius=cfg.env.agent_radius)
        return fit_constraint_model(data, fit_constraint, kind="pairwise" if pairwise else "per_pair",
                                    hidden=m.pairwise_hidden if pairwise else m.hidden, drift=m.drift, lr=m.lr,
                                    batch_size=m.batch_size, epochs=m.epochs, val_fraction=m.val_fraction,
                                    seed=m.seed, threads=None, patience=m.get("patience"),
                                    progress=bool(cfg.progress))  # the run's own thread setting

    return cached_constraint_model(constraint_model_config(cfg), m.cache_dir, fit)


def build_safety_layer(cfg: DictConfig, model, *, differentiable: bool = False) -> SafetyLayer:
    s = cfg.safety
    return SafetyLayer(model, build_constraint(cfg), soft=as_str(s.strategy) == "soft",
                       rho=s.rho, solver=as_str(s.solver), decay=s.decay,
                       disturbance=float(cfg.env.disturbance) if s.robust else 0.0, error_margin=s.error_margin,
                       differentiable=differentiable, on_infeasible=as_str(s.infeasible))
