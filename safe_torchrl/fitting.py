"""From a config to its fitted constraint model: the fit's data set and fit settings, cached.

The fit pipeline's own wiring (which env the data come from, which settings key the cache),
kept apart from the rest of the builders so the cache key hashes only code that decides what
a fit returns (:data:`safe_torchrl.safety.store.FIT_MODULES` names this module).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import NamedTuple

from omegaconf import DictConfig, OmegaConf

from safe_torchrl.config import as_str
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs import make_env
from safe_torchrl.envs.navigation import make_env_kwargs
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import FitReport, fit_constraint_model
from safe_torchrl.safety.store import cached_constraint_model
from safe_torchrl.seeding import rng_preserved, seed_everything

log = logging.getLogger(__name__)

# Env settings that shape the dynamics the constraint model learns.
_DYNAMICS_KEYS = ("n_agents", "agent_radius", "u_multiplier", "max_speed", "goal_tolerance", "safe_separation",
                  "spawn_half_width")


class FittedModel(NamedTuple):
    """A constraint model with where it came from (unpacks as ``model, report, path, reused``)."""

    model: object
    report: FitReport | None
    path: Path
    reused: bool  # read from the cache (True) or fitted now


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


def constraint_model(cfg: DictConfig) -> FittedModel:
    """The fitted constraint model for ``cfg``, from the cache or fitted now (safe init,
    no disturbance, uniform-random actions, on the fit's own random streams)."""
    m = cfg.safety.model

    def fit():
        with rng_preserved():  # the fit's own streams (m.seed); the run's are left as they were
            seed_everything(m.seed)
            env = make_env(m.num_envs, max_steps=m.steps_per_episode, seed=m.seed,
                           **{**make_env_kwargs(cfg.env), "init": "safe", "disturbance": 0.0,
                              "n_agents": fit_agents(cfg)})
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

    return FittedModel(*cached_constraint_model(constraint_model_config(cfg), m.cache_dir, fit))
