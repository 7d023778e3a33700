"""Saving, loading and caching fitted constraint models with the config they were fitted for.

A model file holds the weights, the model's shape, the full fit config and the
fit report. ``cached_constraint_model`` keys the cache on a hash of that config,
so a run with the same env and model config reuses the file and a changed
config can never pick up a stale one; the stored config is compared again on
load. A file lock lets the parallel jobs of a sweep share one fit.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Callable

import torch

from safe_torchrl.safety.fit import FitReport
from safe_torchrl.safety.model import ConstraintModel

log = logging.getLogger(__name__)


def config_key(config: dict) -> str:
    """A stable short hash of a JSON-serializable config."""
    blob = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def save_constraint_model(path: str | os.PathLike, model: ConstraintModel, config: dict,
                          report: FitReport | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"model": model.config(), "state_dict": model.state_dict(), "config": config,
               "report": report.as_dict() if report is not None else None}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # atomic: a reader never sees half a file


def load_constraint_model(path: str | os.PathLike, expected_config: dict | None = None
                          ) -> tuple[ConstraintModel, dict, FitReport | None]:
    """Load a saved model; with ``expected_config``, refuse one fitted for another config."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    stored = payload["config"]
    if expected_config is not None and json.dumps(stored, sort_keys=True, default=str) != json.dumps(
            expected_config, sort_keys=True, default=str):
        raise ValueError(f"constraint model {path} was fitted for another config:\n stored  {stored}\n "
                         f"wanted  {expected_config}")
    model = ConstraintModel(**payload["model"])
    model.load_state_dict(payload["state_dict"])
    model.requires_grad_(False)
    report = FitReport(**payload["report"]) if payload["report"] is not None else None
    return model, stored, report


def cached_constraint_model(config: dict, cache_dir: str | os.PathLike,
                            fit: Callable[[], tuple[ConstraintModel, FitReport]]
                            ) -> tuple[ConstraintModel, FitReport | None, Path, bool]:
    """The model for ``config`` from ``cache_dir``, fitting (and storing) it first if absent.

    Returns (model, report, path, reused).
    """
    cache_dir = Path(cache_dir).expanduser()
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"constraint_model-{config_key(config)}.pt"
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a second job of a sweep waits here, then reuses
        if path.exists():
            model, _, report = load_constraint_model(path, expected_config=config)
            log.info("constraint model reused from %s", path)
            return model, report, path, True
        model, report = fit()
        save_constraint_model(path, model, config, report)
        log.info("constraint model fitted and stored in %s", path)
        return model, report, path, False
