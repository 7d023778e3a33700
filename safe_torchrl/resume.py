"""Resuming a run: whether a checkpoint can continue it, and the config it continues with.

Everything here runs before anything is computed or written: a refused resume leaves the
run directory exactly as it was (Hydra's callback calls :func:`resume_config` before it
creates its own files there).

- :func:`check_checkpoint`: the payload holds every part a run is restored from, its counters
  fit its own config (``0 < iterations_done <= its iterations``, one history row per iteration),
  its weights, moments, env state, history and buffer rows are finite, its counts are integers
  >= 0, its buffer's length fits its storage, and its random streams can be restored;
  :func:`check_belongs`: it is this directory's run's (run id and config, from metrics.json).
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

from safe_torchrl.checkpoint import CHECKPOINT, CheckpointError, load_checkpoint, rng_from_tensors
from safe_torchrl.config import flatten, run_schema
from safe_torchrl.seeding import rng_preserved, set_rng_state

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
    # every weight, the loss's targets, every optimizer moment, the env's state, the history and rates
    for part in ("modules", "optimizers", "env", "history", "train_rates"):
        bad = non_finite(payload[part], part)
        if bad:
            raise CheckpointError(f"{path} holds non-finite values in {', '.join(bad[:3])}: the run diverged or the "
                                  "file is damaged; it was not resumed from (start the run again, e.g. with "
                                  "algo.max_grad_norm=1.0)")
    check_episodes(payload["episodes"], path)
    check_tracker(payload["tracker"], int(config["env"]["num_envs"]), path)
    check_buffer(payload["buffer"], path)
    check_counters(payload, path)
    check_rng(payload["rng"], path)
    check_learning_rates(payload["optimizers"], config, path)
    check_optimizer_moments(payload["optimizers"], payload["faults"], path)


def check_learning_rates(optimizers: dict, config: dict, path: str | Path) -> None:
    """Every optimizer's learning rate is one of its config's (``algo.*_lr``): every learner here
    makes its optimizers with them, and a rate changed in the file would be trained with silently."""
    rates = {float(v) for k, v in flatten(config.get("algo", {})).items() if k.endswith("lr")
             and isinstance(v, (int, float)) and not isinstance(v, bool)}
    bad = [f"optimizers.{name} lr={group.get('lr')!r}" for name, state in optimizers.items() if isinstance(state, dict)
           for group in state.get("param_groups", []) if isinstance(group, dict) and group.get("lr") not in rates]
    if bad:
        raise CheckpointError(f"{path} holds learning rates its config does not ({', '.join(bad[:3])}; the config's: "
                              f"{sorted(rates)}); it is damaged; it was not resumed from")


def check_optimizer_moments(optimizers: dict, faults: dict, path: str | Path) -> None:
    """After a gradient step every optimizer holds its per-parameter state (Adam's moments and step
    count): an emptied one would restart them silently, and the run would go on as no
    uninterrupted run does."""
    steps = faults.get("updates_done", 0)
    if not isinstance(steps, int) or steps <= 0:
        return  # nothing trained yet (or a run from before the count): no state to expect
    empty = [name for name, state in optimizers.items() if isinstance(state, dict) and not state.get("state")]
    if empty:
        raise CheckpointError(f"{path} records {steps} gradient steps but optimizers {', '.join(empty)} hold no "
                              "per-parameter state (moments, step counts); it is damaged; it was not resumed from")


def check_buffer(buffer: dict, path: str | Path) -> None:
    """A replay buffer's storage: its length within its capacity and its cursor, its written rows
    finite (an on-policy learner's empty buffer passes)."""
    storage = buffer.get("_storage")
    if not isinstance(storage, dict) or not isinstance(storage.get("_storage"), dict):
        return  # no tensor storage (nothing stored yet, or the learner keeps none): restoring says the rest
    tensors = [t for t in storage["_storage"].values() if torch.is_tensor(t)]
    capacity = min((t.shape[0] for t in tensors), default=0)
    length = storage.get("_len")
    writer = buffer.get("_writer", {})
    count = writer.get("_write_count") if isinstance(writer, dict) else None
    cursor = writer.get("_cursor") if isinstance(writer, dict) else None
    ok = isinstance(length, int) and not isinstance(length, bool) and 0 <= length <= capacity
    if ok and isinstance(count, int):
        ok = length == min(count, capacity) and (cursor is None or capacity == 0 or cursor == count % capacity)
    if not ok:
        raise CheckpointError(f"{path}: its replay buffer says {length!r} rows (written {count!r}, cursor "
                              f"{cursor!r}) in a storage of {capacity}; it is damaged; it was not resumed from")
    bad = [name for name, t in storage["_storage"].items()
           if torch.is_tensor(t) and t.is_floating_point() and not torch.isfinite(t[:length]).all()]
    if bad:
        raise CheckpointError(f"{path} holds non-finite values in buffer.{', buffer.'.join(bad[:3])}: the file is "
                              "damaged; it was not resumed from")


def check_counters(payload: dict, path: str | Path) -> None:
    """The fault counters and the training rates' counts: integers >= 0, no more interventions or
    infeasible steps than steps, no negative sum or episode count."""
    rates = payload["train_rates"]
    counts = {f"faults.{k}": v for k, v in payload["faults"].items()}
    counts |= {f"train_rates.{k}": rates[k] for k in ("steps", "intervened", "infeasible") if k in rates}
    bad = [f"{k}={v!r}" for k, v in counts.items() if not isinstance(v, int) or isinstance(v, bool) or v < 0]
    steps = rates.get("steps") if isinstance(rates.get("steps"), int) else None
    if steps is not None:  # what a step can be counted as at most once, and sums that cannot be negative
        bad += [f"train_rates.{k}={rates[k]!r} > steps={steps}" for k in ("intervened", "infeasible")
                if isinstance(rates.get(k), int) and rates[k] > steps]
        bad += [f"train_rates.{k}={rates[k]!r}" for k in ("intervention", "slack")
                if isinstance(rates.get(k), (int, float)) and rates[k] < 0]
    episodes = payload["episodes"]
    bad += [f"episodes.{k} holds a negative count" for k in ("collisions", "collisions_inherited", "infeasible_steps")
            if isinstance(episodes.get(k), list) and any(isinstance(x, (int, float)) and x < 0 for x in episodes[k])]
    if bad:
        raise CheckpointError(f"{path} holds counts that cannot be ({', '.join(bad[:3])}: counts are integers >= 0, "
                              "a step counted once); it is damaged; it was not resumed from")


def check_rng(rng: dict, path: str | Path) -> None:
    """The random streams can be restored: they are, then put back as they were."""
    try:
        with rng_preserved():
            set_rng_state(rng_from_tensors(rng))
    except Exception as error:  # noqa: BLE001 - any malformed state: torch, numpy and random raise their own
        raise CheckpointError(f"{path}: its random-stream state (rng) cannot be restored "
                              f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}); it is "
                              "damaged; it was not resumed from") from None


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
    # Episode lengths came later: a checkpoint from before has none (the trainer fills them in as unknown, -1).
    fields = [episodes.get(name) for name in lists] + ([episodes["steps"]] if "steps" in episodes else [])
    by_kind = episodes.get("by_kind", {})
    ok = set(episodes) <= {*lists, "steps", "by_kind"} and all(isinstance(f, list) for f in fields) \
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for f in fields for x in f) \
        and isinstance(by_kind, dict) and all(isinstance(v, (list, tuple)) and len(v) == 2 for v in by_kind.values())
    lengths = {len(f) for f in fields} | {len(x) for v in by_kind.values() for x in v} if ok else set()
    if not ok or len(lengths) > 1 or non_finite(episodes, "episodes"):
        raise CheckpointError(f"{path}: its episode record (episodes) is damaged (fields "
                              f"{sorted(episodes)}, lengths {sorted(lengths)}); it was not resumed from")


def check_tracker(tracker: dict, num_envs: int, path: str | Path) -> None:
    """The per-env running sums: one row per env of the run's env.num_envs, finite."""
    sums = [tracker.get(name) for name in ("reward", "infeasible", "starting")]
    sums += [tracker["steps"]] if "steps" in tracker else []  # absent before episode lengths
    ok = all(torch.is_tensor(t) and t.ndim >= 1 and t.shape[0] == num_envs for t in sums) \
        and isinstance(tracker.get("kinds", {}), dict)
    if not ok or non_finite(tracker, "tracker"):
        raise CheckpointError(f"{path}: its episode tracker (tracker) is damaged or not for env.num_envs={num_envs}; "
                              "it was not resumed from")


def changed_settings(before: dict, now: dict) -> list[str]:
    """The keys of two flat configs whose values differ, except those a resume may change."""
    return sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k) and k not in RESUMABLE_CHANGES)


def check_resumable(stored: dict, requested: dict, iterations_done: int, num_envs: int,
                    run_dir: str | Path | None = None) -> None:
    """Refuse, by name, a setting that differs from the checkpointed run's and would change
    its meaning, or ``episodes`` below the run's own; with ``run_dir``, also a finished run
    that ``requested`` does not extend (it would only rewrite the run's timing). A key the code
    added since the run was written counts at its default: a run of an older version resumes."""
    before, now = flatten(with_defaults(stored)), flatten(requested)
    changed = changed_settings(before, now)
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
    """Refuse a checkpoint that cannot be shown to be this directory's run's: metrics.json (which a
    run writes before its first checkpoint) missing or unreadable, either run id missing, the ids
    differing, or the checkpoint's config not the one metrics.json records for the run."""
    where = Path(run_dir) / CHECKPOINT
    try:
        metrics = json.loads((Path(run_dir) / "metrics.json").read_text())
        metrics_id = metrics.get("run_id")
    except (OSError, ValueError, AttributeError):
        raise CheckpointError(f"{run_dir}/metrics.json is missing or unreadable, so nothing shows that {where} is "
                              "this directory's run (a run writes metrics.json before its first checkpoint); it was "
                              "not resumed from") from None
    if not metrics_id or not payload.get("run_id"):
        raise CheckpointError(f"{where} or {run_dir}/metrics.json carries no run id, so nothing shows that the "
                              "checkpoint is this directory's run; it was not resumed from")
    if metrics_id != payload["run_id"]:
        raise CheckpointError(f"{where} belongs to run {payload['run_id']}, but {run_dir}'s "
                              f"metrics.json is run {metrics_id}'s: the checkpoint was copied from another run's "
                              "directory; it was not resumed from")
    recorded_iterations = metrics.get("iterations")
    done = payload.get("iterations_done")
    if isinstance(recorded_iterations, list) and isinstance(done, int) and len(recorded_iterations) > done:
        raise CheckpointError(f"{where} is from iteration {done}, but {run_dir}/metrics.json records "
                              f"{len(recorded_iterations)} iterations done (the run went on past its last checkpoint, "
                              "e.g. with checkpoint_every=0): a resume would discard the later ones and overwrite "
                              "the run's results; it was not resumed from (start a new run to train further)")
    recorded = metrics.get("config")
    if isinstance(recorded, dict):
        changed = changed_settings(flatten(with_defaults(recorded)), flatten(with_defaults(payload["config"])))
        if changed:
            raise CheckpointError(f"{where} holds a config that differs from the one {run_dir}/metrics.json records "
                                  f"for the run ({', '.join(changed[:3])}); it is damaged; it was not resumed from")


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
