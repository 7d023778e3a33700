"""Tasks: the env of a run from its ``env`` config, for SafeNavigation and any VMAS scenario.

``env.task=navigation`` is :mod:`safe_torchrl.envs.navigation` (the paper's task and case
studies). ``env.task=vmas`` is any VMAS scenario: ``env.scenario`` names one of VMAS's
(``give_way``, ``passage``, ``simple_spread``, ...) or a ``Scenario`` subclass of your own
as ``"package.module:ClassName"``, and ``env.scenario_kwargs`` are its keyword arguments
(``env.n_agents``, when set, is passed as the ``n_agents`` keyword VMAS scenarios use).

Every task's env is built by :func:`make_vmas_env`, so three things hold for all of them:
continuous actions in [-1, 1] (TorchRL's ``ActionScaling`` maps them to the scenario's
``u_range``); the horizon ``max_steps`` is a truncation (TorchRL's ``StepCounter``),
never a termination (a plain ``VmasEnv(max_steps=...)`` reports its time-out as
``terminated``, and a TD target would then stop bootstrapping at every time-out); and
:class:`~safe_torchrl.envs.world.WorldState` adds the world's state to every step.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import json
import warnings

import torch
from torchrl.envs import ActionScaling, StepCounter, TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv

from safe_torchrl import keys
from safe_torchrl.envs.world import WorldGeometry, WorldState, action_norm_limit, vmas_environment, world_geometry

TASKS = ("navigation", "vmas")


def make_vmas_env(scenario, num_envs: int, *, max_steps: int, device="cpu", seed: int | None = None,
                  **scenario_kwargs) -> TransformedEnv:
    """A TorchRL ``VmasEnv`` on ``scenario`` (a name or a ``Scenario`` instance), ``num_envs``
    vectorized, time-outs at ``max_steps`` as truncations, with :class:`WorldState`."""
    if num_envs < 1:
        raise ValueError(f"make_vmas_env: num_envs={num_envs}; it must be >= 1.")
    if max_steps < 1:
        raise ValueError(f"make_vmas_env: max_steps={max_steps}; it must be >= 1.")
    env = VmasEnv(scenario=scenario, num_envs=num_envs, continuous_actions=True,
                  max_steps=None,  # the horizon is StepCounter's truncation, not a VMAS termination
                  device=device, seed=seed, **scenario_kwargs)
    env = TransformedEnv(env, StepCounter(max_steps)).append_transform(WorldState())
    space = env.full_action_spec[keys.ACTION].space
    if not (torch.all(space.low == -1) and torch.all(space.high == 1)):  # the policy acts in [-1, 1]
        env = env.append_transform(ActionScaling(in_keys_inv=[keys.ACTION]))
    return env


def load_scenario(name: str):
    """A VMAS scenario name as VmasEnv takes it, or an instance of ``"module:Class"``."""
    if ":" not in name:
        return name
    module, _, cls = name.partition(":")
    try:
        return getattr(importlib.import_module(module), cls)()
    except (ImportError, AttributeError) as error:
        raise ValueError(f"env.scenario={name!r}: cannot load {cls!r} from module {module!r} ({error}); give "
                         f"'package.module:ClassName' of a vmas.simulator.scenario.BaseScenario subclass") from error


def vmas_task_kwargs(env_cfg) -> dict:
    """The scenario keyword arguments of a ``task=vmas`` config."""
    kwargs = dict(env_cfg.get("scenario_kwargs") or {})
    if env_cfg.get("n_agents") is not None:
        kwargs["n_agents"] = int(env_cfg.n_agents)
    return kwargs


def build_task_env(env_cfg, *, num_envs: int, seed: int | None, device="cpu", max_steps: int | None = None,
                   **navigation_overrides):
    """The env of ``env_cfg`` (``max_steps`` default: ``env_cfg.max_steps``). ``navigation_overrides``
    (``init``, ``disturbance``, ``n_agents``) replace navigation settings, e.g. for the fit's data."""
    max_steps = env_cfg.max_steps if max_steps is None else max_steps
    task = env_cfg.get("task", "navigation")
    task = str(getattr(task, "value", task))
    if task == "navigation":
        from safe_torchrl.envs.navigation import make_env, make_env_kwargs

        return make_env(num_envs, max_steps=max_steps, device=device, seed=seed,
                        **{**make_env_kwargs(env_cfg), **navigation_overrides})
    kwargs = vmas_task_kwargs(env_cfg)
    if "n_agents" in navigation_overrides and navigation_overrides["n_agents"] is not None:
        kwargs["n_agents"] = navigation_overrides["n_agents"]
    return make_vmas_env(load_scenario(str(env_cfg.scenario)), num_envs, max_steps=max_steps, device=device,
                         seed=seed, **kwargs)


@functools.lru_cache(maxsize=32)
def _probe(key: str) -> tuple[WorldGeometry, int, int]:
    env_cfg = json.loads(key)
    # the probe draws from VMAS's streams; the run's are left as they were
    from safe_torchrl.seeding import rng_preserved

    with rng_preserved(), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = build_task_env(_Cfg(env_cfg), num_envs=1, seed=0, max_steps=1)
    unused = [str(w.message) for w in caught if "passed but not used by the scenario" in str(w.message)]
    if unused:
        env.close()
        raise ValueError(f"env.scenario_kwargs: {unused[0].split(' This will')[0]} Remove the keys the scenario "
                         f"{env_cfg.get('scenario')!r} does not take (its make_world lists the ones it reads).")
    try:
        geometry = world_geometry(vmas_environment(env).world)
        observation = env.observation_spec[keys.OBSERVATION].shape[-1]
        action = env.full_action_spec[keys.ACTION].shape[-1]
        if env_cfg.get("task", "navigation") == "vmas":  # navigation's action set is the box
            with rng_preserved():
                geometry = dataclasses.replace(geometry, action_norm=action_norm_limit(env))
    finally:
        env.close()
    return geometry, observation, action


class _Cfg(dict):
    """A plain dict read like a config (``cfg.key``, ``cfg.get``)."""

    __getattr__ = dict.get


def probe_task(env_cfg) -> tuple[WorldGeometry, int, int]:
    """(geometry, observation size, action size) of a task, from a one-env build (cached per settings).
    Raises ValueError naming the key when the scenario is unknown or rejects its keyword arguments."""
    from omegaconf import OmegaConf

    plain = OmegaConf.to_container(env_cfg, resolve=True, enum_to_str=True) if OmegaConf.is_config(env_cfg) \
        else dict(env_cfg)
    plain.pop("num_envs", None)
    try:
        return _probe(json.dumps(plain, sort_keys=True, default=str))
    except ValueError:
        raise
    except (AssertionError, TypeError, KeyError, AttributeError) as error:
        if plain.get("task") == "vmas":
            raise ValueError(
                f"env.scenario={plain.get('scenario')!r} with env.scenario_kwargs={plain.get('scenario_kwargs')} "
                f"(env.n_agents={plain.get('n_agents')}) could not be built: {error}. Name a VMAS scenario "
                f"(vmas.scenarios, e.g. give_way, passage, simple_spread) or 'package.module:ClassName', and "
                f"only keyword arguments it takes.") from error
        raise




def task_label(cfg) -> str:
    """The task's name for tables and titles: ``navigation``, or the VMAS scenario's (its class for
    ``module:Class``)."""
    task = cfg.env.get("task", "navigation")
    if str(getattr(task, "value", task)) == "navigation":
        return "navigation"
    return str(cfg.env.scenario).rpartition(":")[2].rpartition("/")[2]


def task_geometry(env_cfg) -> WorldGeometry:
    """The task's :class:`WorldGeometry` (radii, static segments, arena, integrator constants)."""
    return probe_task(env_cfg)[0]


def team_size(env_cfg) -> int:
    """The task's number of agents: ``env.n_agents``, or the scenario's own when that is null."""
    return int(env_cfg.n_agents) if env_cfg.get("n_agents") is not None else task_geometry(env_cfg).n_agents


def contact_distance(geometry: WorldGeometry, kind: str) -> float:
    """The centre distance at which bodies of ``kind`` touch: the two largest radii for agent_agent,
    the largest radius for the static kinds."""
    radii = sorted(geometry.radii, reverse=True)
    return radii[0] + radii[1] if kind == "agent_agent" else radii[0]


def constraint_margins(cfg) -> dict[str, float]:
    """Each kind's margin in ``cfg.safety.constraints``: its key (``safety.margin``,
    ``safety.obstacle_margin``, ``safety.arena_margin``), or where null the contact distance plus
    the one-step reach of the bodies that close it (two agents for agent_agent, one for the
    static kinds): :func:`~safe_torchrl.envs.world.one_step_reach`, from dt, drag and control."""
    from safe_torchrl.envs.world import one_step_reach

    keys_of = {"agent_agent": "margin", "agent_obstacle": "obstacle_margin", "arena": "arena_margin"}
    margins = {}
    for kind in (str(getattr(k, "value", k)) for k in cfg.safety.constraints):
        value = cfg.safety.get(keys_of[kind])
        if value is None:
            geometry = task_geometry(cfg.env)
            value = contact_distance(geometry, kind) + (2 if kind == "agent_agent" else 1) * one_step_reach(geometry)
        margins[kind] = float(value)
    return margins


def static_rows_decay(cfg) -> float:
    """The obstacle and arena rows' decay: ``safety.static_decay``, or where null the smaller of
    ``safety.decay`` and the task's :func:`~safe_torchrl.envs.world.braking_share`."""
    from safe_torchrl.envs.world import braking_share

    if cfg.safety.get("static_decay") is not None:
        return float(cfg.safety.static_decay)
    return min(float(cfg.safety.decay), braking_share(task_geometry(cfg.env)))


MARGIN_KEYS = {"agent_agent": "safety.margin", "agent_obstacle": "safety.obstacle_margin", "arena": "safety.arena_margin"}

__all__ = ["MARGIN_KEYS", "TASKS", "build_task_env", "constraint_margins", "contact_distance", "load_scenario", "task_label",
           "make_vmas_env", "probe_task", "static_rows_decay", "task_geometry", "team_size", "vmas_task_kwargs"]
