"""Resuming a run: whether a checkpoint can continue it, and the config it continues with.

Everything here runs before anything is computed or written: a refused resume leaves the
run directory exactly as it was (Hydra's callback calls :func:`resume_config` before it
creates its own files there).

- :func:`check_checkpoint`: the payload holds every part a run is restored from, its counters
  fit its own config (``0 < iterations_done <= its iterations``, one history row per iteration)
  and its weights are finite.
- :func:`check_resumable`: the command changes nothing that changes the run's meaning, and
  ``episodes`` is not lowered.
- :func:`resume_config`: the stored config with the command's overrides, both checked.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from safe_torchrl.checkpoint import CHECKPOINT, CheckpointError, load_checkpoint
from safe_torchrl.config import flatten, run_schema

# Settings a resumed run may change: they do not change what the run computes (``episodes``
# may be raised, to extend the run).
RESUMABLE_CHANGES = {"episodes", "progress", "threads", "logger", "resume", "device", "checkpoint_every",
                     "test_every", "test_episodes_periodic", "safety.model.cache_dir"}

# What a checkpoint must hold, and the type of each part.
PARTS = {"iterations_done": int, "config": dict, "modules": dict, "optimizers": dict, "buffer": dict, "rng": dict,
         "env": dict, "tracker": dict, "episodes": dict, "train_rates": dict, "history": list, "faults": dict}
MODULES = ("actor", "critic")  # every learner saves these; the rest of its state is its own


def check_checkpoint(payload: dict, path: str | Path) -> None:
    """Refuse, naming ``path`` and the part, a checkpoint that cannot continue its run."""
    missing = [k for k, kind in PARTS.items() if not isinstance(payload.get(k), kind) or isinstance(payload.get(k), bool)]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)} (or holds the wrong type there): it is not a "
                              f"complete checkpoint of this code; it was not resumed from")
    lacking = [m for m in MODULES if not isinstance(payload["modules"].get(m), dict)]
    lacking += [f"optimizers.{o}" for o in ("actor", "critic") if not isinstance(payload["optimizers"].get(o), dict)]
    if lacking:
        raise CheckpointError(f"{path} lacks the state of {', '.join(lacking)}; it was not resumed from")
    config = payload["config"]
    try:
        iterations = math.ceil(int(config["episodes"]) / int(config["env"]["num_envs"]))
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        raise CheckpointError(f"{path} holds no usable config (episodes, env.num_envs); it was not resumed from"
                              ) from None
    done = payload["iterations_done"]
    if not 0 < done <= iterations:
        raise CheckpointError(f"{path} says iterations_done={done}, but its run has {iterations} iterations "
                              f"(episodes={config['episodes']}, env.num_envs={config['env']['num_envs']}); it is "
                              "damaged; it was not resumed from")
    if len(payload["history"]) != done:
        raise CheckpointError(f"{path} has {len(payload['history'])} history rows for iterations_done={done}; it is "
                              "damaged; it was not resumed from")
    for name in MODULES:
        bad = [k for k, v in payload["modules"][name].items() if torch.is_tensor(v) and v.is_floating_point()
               and not torch.isfinite(v).all()]
        if bad:
            raise CheckpointError(f"{path} holds non-finite {name} weights ({', '.join(bad[:3])}): the run diverged "
                                  "or the file is damaged; it was not resumed from (start the run again, e.g. with "
                                  "algo.max_grad_norm=1.0)")


def check_resumable(stored: dict, requested: dict, iterations_done: int, num_envs: int) -> None:
    """Refuse, by name, a setting that differs from the checkpointed run's and would change
    its meaning, or ``episodes`` below the run's own."""
    before, now = flatten(stored), flatten(requested)
    changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k) and k not in RESUMABLE_CHANGES)
    if changed:
        detail = ", ".join(f"{k}={now.get(k)!r} (the run has {before.get(k)!r})" for k in changed)
        raise CheckpointError(f"cannot resume with changed settings: {detail}; drop these overrides "
                              f"(only {sorted(RESUMABLE_CHANGES)} may change)")
    floor = max(int(stored["episodes"]), iterations_done * num_envs)
    if requested["episodes"] < floor:
        raise CheckpointError(f"episodes={requested['episodes']} is below the run's episodes={stored['episodes']} "
                              f"({iterations_done * num_envs} already collected); episodes may only be raised")


def load_resumable(run_dir: str | Path) -> dict:
    """The checkpoint of ``run_dir``, read and checked (:func:`check_checkpoint`)."""
    payload = load_checkpoint(run_dir)
    check_checkpoint(payload, Path(run_dir) / CHECKPOINT)
    return payload


def resume_config(cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """The config of the run ``cfg.resume`` names: the one stored in its checkpoint, with the
    command line's ``overrides`` (other than ``resume``) applied on top, refused (``ValueError``
    naming ``resume``) when the checkpoint is missing, damaged, or the overrides change the run."""
    run_dir = Path(str(cfg.resume))
    if not run_dir.is_dir():
        raise ValueError(f"config: resume={cfg.resume!r} is invalid: no such run directory; give the directory "
                         "of a run that wrote checkpoint.pt")
    try:
        payload = load_resumable(run_dir)
        try:
            stored = OmegaConf.merge(run_schema(payload["config"]["algo"]["name"]), payload["config"])
        except Exception as error:  # noqa: BLE001 - omegaconf's errors for an unknown key or a bad value
            raise CheckpointError(f"{run_dir / CHECKPOINT} holds a config this code does not read "
                                  f"({type(error).__name__}: {str(error).splitlines()[0]}); it was not resumed from"
                                  ) from None
        for override in overrides:
            key = override.split("=", 1)[0].lstrip("+~")
            if key != "resume" and not key.startswith("hydra"):
                OmegaConf.update(stored, key, OmegaConf.select(cfg, key), merge=False)
        stored.resume = cfg.resume
        check_resumable(payload["config"], OmegaConf.to_container(stored, resolve=True, enum_to_str=True),
                        payload["iterations_done"], int(payload["config"]["env"]["num_envs"]))
    except CheckpointError as error:
        raise ValueError(f"config: resume={cfg.resume!r} is invalid: {error}") from None
    return stored
