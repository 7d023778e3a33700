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

import json
import math
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from safe_torchrl.checkpoint import CHECKPOINT, CheckpointError, load_checkpoint
from safe_torchrl.config import flatten, run_schema

# Settings a resumed run may change: they do not change what the run computes (``episodes``
# may be raised, to extend the run).
RESUMABLE_CHANGES = {"episodes", "progress", "threads", "logger", "resume", "device", "checkpoint_every",
                     "test_every", "test_episodes_periodic", "safety.model.cache_dir",
                     "safety.model.lock_timeout_s"}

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
    for part in ("modules", "optimizers"):  # every weight, the loss's targets, every optimizer moment
        bad = non_finite(payload[part], part)
        if bad:
            raise CheckpointError(f"{path} holds non-finite values in {', '.join(bad[:3])}: the run diverged or the "
                                  "file is damaged; it was not resumed from (start the run again, e.g. with "
                                  "algo.max_grad_norm=1.0)")
    check_episodes(payload["episodes"], path)
    check_tracker(payload["tracker"], int(config["env"]["num_envs"]), path)


def non_finite(node, prefix: str) -> list[str]:
    """The dotted paths of the floating tensors (or floats) in ``node`` that are not all finite."""
    if torch.is_tensor(node):
        return [prefix] if node.is_floating_point() and not torch.isfinite(node).all() else []
    if isinstance(node, float):
        return [] if math.isfinite(node) else [prefix]
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, (list, tuple)) else ()
    return [bad for key, value in items for bad in non_finite(value, f"{prefix}.{key}")]


def check_episodes(episodes: dict, path: str | Path) -> None:
    """The episode record: the fields of :class:`~safe_torchrl.metrics.Episodes`, one value per episode each."""
    lists = ("reward", "collisions", "collisions_inherited", "infeasible_steps")
    fields = [episodes.get(name) for name in lists]
    by_kind = episodes.get("by_kind", {})
    ok = set(episodes) <= {*lists, "by_kind"} and all(isinstance(f, list) for f in fields) \
        and isinstance(by_kind, dict) and all(isinstance(v, (list, tuple)) and len(v) == 2 for v in by_kind.values())
    lengths = {len(f) for f in fields} | {len(x) for v in by_kind.values() for x in v} if ok else set()
    if not ok or len(lengths) > 1 or non_finite(episodes, "episodes"):
        raise CheckpointError(f"{path}: its episode record (episodes) is damaged (fields "
                              f"{sorted(episodes)}, lengths {sorted(lengths)}); it was not resumed from")


def check_tracker(tracker: dict, num_envs: int, path: str | Path) -> None:
    """The per-env running sums: one row per env of the run's env.num_envs, finite."""
    sums = [tracker.get(name) for name in ("reward", "infeasible", "starting")]
    ok = all(torch.is_tensor(t) and t.ndim >= 1 and t.shape[0] == num_envs for t in sums) \
        and isinstance(tracker.get("kinds", {}), dict)
    if not ok or non_finite(tracker, "tracker"):
        raise CheckpointError(f"{path}: its episode tracker (tracker) is damaged or not for env.num_envs={num_envs}; "
                              "it was not resumed from")


def check_resumable(stored: dict, requested: dict, iterations_done: int, num_envs: int,
                    run_dir: str | Path | None = None) -> None:
    """Refuse, by name, a setting that differs from the checkpointed run's and would change
    its meaning, or ``episodes`` below the run's own; with ``run_dir``, also a finished run
    that ``requested`` does not extend (it would only rewrite the run's timing). A key the code
    added since the run was written counts at its default: a run of an older version resumes."""
    before, now = flatten(with_defaults(stored)), flatten(requested)
    changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k) and k not in RESUMABLE_CHANGES)
    if changed:
        detail = ", ".join(f"{k}={now.get(k)!r} (the run has {before.get(k)!r})" for k in changed)
        raise CheckpointError(f"cannot resume with changed settings: {detail}; drop these overrides "
                              f"(only {sorted(RESUMABLE_CHANGES)} may change)")
    floor = max(int(stored["episodes"]), iterations_done * num_envs)
    if requested["episodes"] < floor:
        raise CheckpointError(f"episodes={requested['episodes']} is below the run's episodes={stored['episodes']} "
                              f"({iterations_done * num_envs} already collected); episodes may only be raised")
    if run_dir is not None and run_status(run_dir) == "completed" and \
            math.ceil(requested["episodes"] / num_envs) <= iterations_done:
        raise CheckpointError(f"{run_dir} is a finished run ({iterations_done * num_envs} episodes); there is "
                              f"nothing to resume: raise episodes above {iterations_done * num_envs} to extend it")


def run_status(run_dir: str | Path) -> str | None:
    """The ``status`` in ``run_dir/metrics.json`` (None when it is missing or unreadable)."""
    try:
        return json.loads((Path(run_dir) / "metrics.json").read_text()).get("status")
    except (OSError, ValueError, AttributeError):
        return None


def check_belongs(payload: dict, run_dir: str | Path) -> None:
    """Refuse a checkpoint that another run wrote: its ``run_id`` differs from metrics.json's."""
    try:
        metrics_id = json.loads((Path(run_dir) / "metrics.json").read_text()).get("run_id")
    except (OSError, ValueError, AttributeError):
        return
    if metrics_id and payload.get("run_id") and metrics_id != payload["run_id"]:
        raise CheckpointError(f"{Path(run_dir) / CHECKPOINT} belongs to run {payload['run_id']}, but {run_dir}'s "
                              f"metrics.json is run {metrics_id}'s: the checkpoint was copied from another run's "
                              "directory; it was not resumed from")


def load_resumable(run_dir: str | Path) -> dict:
    """The checkpoint of ``run_dir``, read and checked (:func:`check_checkpoint`)."""
    payload = load_checkpoint(run_dir)
    check_checkpoint(payload, Path(run_dir) / CHECKPOINT)
    check_belongs(payload, run_dir)
    return payload


def with_defaults(stored: dict) -> dict:
    """``stored`` (a checkpoint's config) with the schema's defaults for the keys it lacks."""
    try:
        return OmegaConf.to_container(OmegaConf.merge(run_schema(stored["algo"]["name"]), stored), resolve=True,
                                      enum_to_str=True)
    except Exception:  # noqa: BLE001 - a config this code does not read: compared as stored (and refused)
        return stored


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
                        payload["iterations_done"], int(payload["config"]["env"]["num_envs"]), run_dir=run_dir)
    except CheckpointError as error:
        raise ValueError(f"config: resume={cfg.resume!r} is invalid: {error}") from None
    return stored
