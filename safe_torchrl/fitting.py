"""From a config to its fitted constraint model: the fit's data set and fit settings, cached.

The fit pipeline's own wiring (which env the data come from, which settings key the cache),
kept apart from the rest of the builders so the cache key hashes only code that decides what
a fit returns (:data:`safe_torchrl.safety.store.FIT_MODULES` names this module).
"""
from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import NamedTuple

from omegaconf import DictConfig, OmegaConf

from safe_torchrl.config import as_str
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs.tasks import build_task_env, task_geometry, team_size
from safe_torchrl.obstacles import STATIC_KINDS, StaticConstraint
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
    return cfg.safety.model.get("fit_agents") or team_size(cfg.env)


def _task_key(cfg: DictConfig) -> dict:
    """The task settings that shape the dynamics a model learns."""
    if as_str(cfg.env.task) == "navigation":
        env = {k: cfg.env.get(k) for k in _DYNAMICS_KEYS}
        # What a per-pair model reads is the observation: another observation is another model. Keyed
        # only where it is not the paper's, so that the keys (and caches) of paper-observation runs stay.
        if as_str(cfg.env.get("observation", "paper")) != "paper":
            env["observation"] = as_str(cfg.env.observation)
            env["observe_k"] = int(cfg.env.get("observe_k", 4))
    else:
        env = {"task": "vmas", "scenario": cfg.env.scenario,
               "scenario_kwargs": OmegaConf.to_container(cfg.env.scenario_kwargs, resolve=True)}
    env["n_agents"] = fit_agents(cfg)
    return env


def constraint_model_config(cfg: DictConfig, kind: str = "agent_agent") -> dict:
    """Everything the fitted model of ``kind``'s rows depends on: the cache key."""
    model = OmegaConf.to_container(cfg.safety.model, resolve=True, enum_to_str=True)
    model.pop("cache_dir")
    model.pop("lock_timeout_s", None)  # where and how long to wait: not what the model is
    if kind == "agent_agent":
        return {"constraint": "pairwise_distance", "env": _task_key(cfg), "model": model}
    static = {k: model[k] for k in ("episodes", "steps_per_episode", "num_envs", "pairwise_hidden", "drift", "lr",
                                    "batch_size", "epochs", "patience", "val_fraction", "seed")}
    static["rows_per_agent"] = int(cfg.safety.obstacle_k) if kind == "agent_obstacle" else None
    return {"constraint": kind, "env": _task_key(cfg), "model": static}


def _fit_data(cfg: DictConfig):
    """The fit's data set: uniform-random actions on the task (navigation: safe init, no disturbance,
    uniform goals, which no dynamics reads: the data and the cache key do not depend on them), on
    the fit's own random streams."""
    m = cfg.safety.model
    with rng_preserved():  # the fit's own streams (m.seed); the run's are left as they were
        seed_everything(m.seed)
        env = build_task_env(cfg.env, num_envs=m.num_envs, seed=m.seed, max_steps=m.steps_per_episode,
                             **({"init": "safe", "disturbance": 0.0, "goal_separation": 0.0, "n_agents": fit_agents(cfg)}
                                if as_str(cfg.env.task) == "navigation" else {"n_agents": cfg.safety.model.fit_agents}))
        data = collect_random_transitions(env, m.episodes, m.steps_per_episode)
        env.close()
    log.info("constraint model: %d random-policy transitions collected", len(data))
    return data


def shared_fit_data(cfg: DictConfig):
    """A callable giving the fit's data set, collected on its first call only: the models of a run's
    kinds are fitted on the same data (those that are cached collect none)."""
    return functools.cache(lambda: _fit_data(cfg))


def static_models(cfg: DictConfig, data=None) -> list[FittedModel]:
    """The fitted models of the obstacle and arena rows in ``safety.constraints`` (in its order), each
    one shared network (:class:`~safe_torchrl.safety.static_model.StaticConstraintModel`), cached.
    ``data``: a :func:`shared_fit_data` (default: a fresh one)."""
    m = cfg.safety.model
    data = data or shared_fit_data(cfg)
    out = []
    for kind in (as_str(k) for k in cfg.safety.constraints):
        if kind not in STATIC_KINDS:
            continue
        geometry = task_geometry(cfg.env)

        def fit(kind=kind, geometry=geometry):
            import torch

            transitions = data()
            constraint = StaticConstraint(kind, transitions.n_agents, 0.0, arena=geometry.arena, k=cfg.safety.obstacle_k,
                                          thickness=torch.tensor(geometry.segment_thickness),
                                          num_segments=geometry.num_segments)
            return fit_constraint_model(transitions, constraint, kind="static", hidden=m.pairwise_hidden, drift=m.drift,
                                        lr=m.lr, batch_size=m.batch_size, epochs=m.epochs, val_fraction=m.val_fraction,
                                        seed=m.seed, threads=None, patience=m.get("patience"),
                                        progress=bool(cfg.progress))

        out.append(FittedModel(*cached_constraint_model(constraint_model_config(cfg, kind), m.cache_dir, fit,
                                                        lock_timeout_s=lock_timeout(cfg))))
    return out


def constraint_model(cfg: DictConfig, data=None) -> FittedModel:
    """The fitted constraint model for ``cfg``, from the cache or fitted now (safe init,
    no disturbance, uniform-random actions, on the fit's own random streams). ``data``: a
    :func:`shared_fit_data` (default: a fresh one)."""
    m = cfg.safety.model
    data_source = data or shared_fit_data(cfg)

    def fit():
        data = data_source()
        pairwise = as_str(m.get("kind", "per_pair")) == "pairwise"
        fit_constraint = CollisionAvoidance(fit_agents(cfg), 1.0)  # the margin is only the bound: not in the fit
        return fit_constraint_model(data, fit_constraint, kind="pairwise" if pairwise else "per_pair",
                                    hidden=m.pairwise_hidden if pairwise else m.hidden, drift=m.drift, lr=m.lr,
                                    batch_size=m.batch_size, epochs=m.epochs, val_fraction=m.val_fraction,
                                    seed=m.seed, threads=None, patience=m.get("patience"),
                                    progress=bool(cfg.progress))  # the run's own thread setting

    return FittedModel(*cached_constraint_model(constraint_model_config(cfg), m.cache_dir, fit,
                                                lock_timeout_s=lock_timeout(cfg)))


def lock_timeout(cfg: DictConfig) -> float:
    """safety.model.lock_timeout_s (a config from before the key: the default)."""
    from safe_torchrl.safety.store import LOCK_TIMEOUT_S

    return float(cfg.safety.model.get("lock_timeout_s", LOCK_TIMEOUT_S))
