"""Saving, loading and caching fitted constraint models with the config they were fitted for.

A model file holds the weights, the model's shape, the full fit config and the
fit report. ``cached_constraint_model`` keys the cache on a hash of that config
plus a file-format version and the versions of the code the fit depends on
(safe_torchrl, torch, torchrl, tensordict, vmas, and a hash of the fit's own
source), so a run with the same env and
model config on the same code reuses the file and anything else refits; the
stored key is compared again on load. A file lock lets the parallel jobs of a
sweep share one fit; a job that waits for it says who holds it and gives up after
``lock_timeout_s`` (a fitting process that was stopped or hung never blocks the next run forever). A cached file that cannot be read (truncated, garbage,
empty) or holds non-finite numbers is logged with its path, moved aside and
refitted under the lock; a fit that gives non-finite numbers is refused.
"""
from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import json
import logging
import math
import os
import socket
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Callable

import torch

from safe_torchrl.atomic import SaveError, atomic_write
from safe_torchrl.errors import SafeTorchRLError
from safe_torchrl.safety.fit import FitReport
from safe_torchrl.safety.model import ConstraintModel
from safe_torchrl.safety.pairwise import PairwiseConstraintModel
from safe_torchrl.seeding import rng_preserved

log = logging.getLogger(__name__)

FORMAT_VERSION = 4  # bump when the file layout or the fit's meaning changes (4: the behaviour probe)
PROBE_RTOL = 1e-4  # a loaded model's probe outputs may differ from the stored ones by this, relative
PROBE_LIMIT = 1e6  # no sane sensitivity or drift of a distance per unit action reaches this
FIT_DEPENDENCIES = ("safe_torchrl", "torch", "torchrl", "tensordict", "vmas")


class DamagedModelFile(SafeTorchRLError, ValueError):
    """A saved constraint model that cannot be used: unreadable, incomplete, non-finite, changed
    since it was saved, or of another config."""


class CacheDirError(SafeTorchRLError, ValueError):
    """A constraint-model cache directory that cannot be used (not a directory, not creatable...)."""


class CacheLockTimeout(SafeTorchRLError, TimeoutError):
    """Another process held a cache entry's lock for longer than the wait allowed."""


LOCK_TIMEOUT_S = 3600.0  # safety.model.lock_timeout_s: the slowest paper-scale fit here takes minutes
LOCK_POLL_S = 0.2


def take_lock(lock, lock_path: Path, timeout_s: float) -> None:
    """``flock`` ``lock`` exclusively, waiting at most ``timeout_s``; then record this process
    as the holder (pid, host, time) in the lock file, for the next waiter's message."""
    deadline = time.monotonic() + timeout_s
    waited = False
    while True:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            holder = _lock_holder(lock_path)
            if not waited:
                log.info("waiting for the constraint-model cache lock %s (held by %s, which is fitting this model); "
                         "giving up after %g s (safety.model.lock_timeout_s)", lock_path, holder, timeout_s)
                waited = True
            if time.monotonic() >= deadline:
                raise CacheLockTimeout(
                    f"waited {timeout_s:g} s for the constraint-model cache lock {lock_path}, held by {holder}. If "
                    "that process is stopped or hung, end it; or let it finish and rerun; or set "
                    "safety.model.cache_dir to another directory, or raise safety.model.lock_timeout_s") from None
            time.sleep(LOCK_POLL_S)
    lock.seek(0)
    lock.truncate()
    lock.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    lock.flush()


def _lock_holder(lock_path: Path) -> str:
    try:
        return lock_path.read_text().strip() or "another process"
    except OSError:
        return "another process"


@torch.no_grad()
def behaviour_probe(model) -> torch.Tensor:
    """The model's sensitivities and drift on a fixed random input (seed 0), flattened: what a
    file stores to recognise its own weights on load."""
    gen = torch.Generator().manual_seed(0)
    with rng_preserved():
        if model.kind == "pairwise":
            g, drift = model.sensitivities(torch.randn(8, 3, 4, generator=gen))
        elif model.kind == "static":
            from safe_torchrl.obstacles import StaticConstraint

            constraint = StaticConstraint("arena", 3, 0.0, arena=(1.0, 1.0))
            g, drift = model.sensitivities(constraint, torch.randn(8, 3, 4, generator=gen) * 0.5, None,
                                           constraint.rows(torch.zeros(8, 3, 4), None))
        else:
            g, drift = model(torch.randn(8, model.state_dim, generator=gen))
    return torch.cat([g.flatten(), drift.flatten()]).double()


def check_behaviour(model, stored_probe, source: str) -> None:
    """Refuse a model whose probe outputs are absurd or differ from ``stored_probe``, naming ``source``."""
    probe = behaviour_probe(model)
    if not torch.isfinite(probe).all() or probe.abs().max() > PROBE_LIMIT:
        raise DamagedModelFile(f"constraint model from {source} predicts absurd values (|output| up to "
                               f"{probe.abs().max().item():.3g}) on known states: the file is damaged")
    if stored_probe is not None and not (torch.is_tensor(stored_probe) and stored_probe.shape == probe.shape
                                         and torch.allclose(probe, stored_probe.double(), rtol=PROBE_RTOL,
                                                            atol=PROBE_RTOL * float(probe.abs().max()))):
        raise DamagedModelFile(f"constraint model from {source} predicts other values than when it was saved: "
                               "its weights were changed; the file is damaged")


def dependency_versions() -> dict[str, str]:
    """The installed versions of the packages a fit's result depends on."""
    versions = {}
    for name in FIT_DEPENDENCIES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = "unknown"
    return versions


# The modules whose code decides what a fit returns (data collection, signals, model, fit).
FIT_MODULES = ("safe_torchrl.envs.navigation", "safe_torchrl.envs.tasks", "safe_torchrl.envs.world",
               "safe_torchrl.constraints", "safe_torchrl.obstacles", "safe_torchrl.safety.data",
               "safe_torchrl.safety.model", "safe_torchrl.safety.pairwise", "safe_torchrl.safety.static_model",
               "safe_torchrl.safety.fit", "safe_torchrl.seeding", "safe_torchrl.fitting")


def code_digest() -> str:
    """A hash of the source of ``FIT_MODULES``: an edited fit pipeline never reuses an old model."""
    digest = hashlib.sha256()
    for name in FIT_MODULES:
        spec = importlib.util.find_spec(name)
        digest.update(Path(spec.origin).read_bytes() if spec and spec.origin else name.encode())
    return digest.hexdigest()[:16]


def cache_entry(config: dict) -> dict:
    """What a cached model is keyed on: the fit config, the format and the code versions."""
    return {"format": FORMAT_VERSION, "versions": dependency_versions(), "code": code_digest(), "fit": config}


def check_finite(model: ConstraintModel, report: FitReport | None, source: str) -> None:
    """Refuse non-finite weights or a non-finite fit report, naming ``source``."""
    bad = [name for name, value in model.state_dict().items() if not torch.isfinite(value).all()]
    if report is not None:
        for key, value in report.as_dict().items():
            values = value if isinstance(value, list) else [value]
            if any(isinstance(v, float) and not math.isfinite(v) for v in values):
                bad.append(f"report.{key}")
    if bad:
        raise DamagedModelFile(
            f"constraint model from {source} has non-finite values in {bad}: the fit diverged or the file is "
            "damaged. Lower safety.model.lr, check the env settings (e.g. env.u_multiplier), or delete the file.")


def config_key(config: dict) -> str:
    """A stable short hash of a JSON-serializable config."""
    blob = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def model_from_config(config: dict):
    """An unfitted model of the kind and shape ``config`` (a model's ``config()``) describes."""
    config = dict(config)
    kind = config.pop("kind", "per_pair")  # files from before the pairwise model have no kind
    if kind == "static":
        from safe_torchrl.safety.static_model import StaticConstraintModel

        return StaticConstraintModel(**config)
    return PairwiseConstraintModel(**config) if kind == "pairwise" else ConstraintModel(**config)


def save_constraint_model(path: str | os.PathLike, model: ConstraintModel, config: dict,
                          report: FitReport | None = None) -> None:
    payload = {"model": model.config(), "state_dict": model.state_dict(), "config": config,
               "report": report.as_dict() if report is not None else None, "probe": behaviour_probe(model)}
    atomic_write(path, lambda f: torch.save(payload, f))  # makes the directory; a reader never sees half a file


def load_constraint_model(path: str | os.PathLike, expected_config: dict | None = None
                          ) -> tuple[ConstraintModel, dict, FitReport | None]:
    """Load a saved model; with ``expected_config``, refuse one fitted for another config."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        stored, shape, state_dict, report_dict = (payload["config"], payload["model"], payload["state_dict"],
                                                  payload["report"])
    except Exception as error:  # noqa: BLE001 - any unreadable file is reported the same way
        # torch's own message would suggest weights_only=False, which is unsafe: name the failure only.
        size = Path(path).stat().st_size if Path(path).exists() else 0
        raise DamagedModelFile(f"constraint model file {path} ({size} bytes) cannot be read as a saved "
                               f"model ({type(error).__name__}): it is truncated, empty or not a model file"
                               ) from None
    if expected_config is not None and json.dumps(stored, sort_keys=True, default=str) != json.dumps(
            expected_config, sort_keys=True, default=str):
        raise DamagedModelFile(f"constraint model {path} was fitted for another config:\n stored  {stored}\n "
                               f"wanted  {expected_config}")
    try:
        with rng_preserved():  # the constructor's random init would shift the caller's torch stream
            model = model_from_config(shape)
        model.load_state_dict(state_dict)
        report = FitReport(**report_dict) if report_dict is not None else None
    except Exception as error:  # noqa: BLE001
        raise DamagedModelFile(f"constraint model file {path} is incomplete ({type(error).__name__}: {error})"
                               ) from error
    model.requires_grad_(False)
    check_finite(model, report, str(path))
    check_behaviour(model, payload.get("probe"), str(path))
    return model, stored, report


def cached_constraint_model(config: dict, cache_dir: str | os.PathLike,
                            fit: Callable[[], tuple[ConstraintModel, FitReport]], *,
                            lock_timeout_s: float = LOCK_TIMEOUT_S
                            ) -> tuple[ConstraintModel, FitReport | None, Path, bool]:
    """The model for ``config`` from ``cache_dir``, fitting (and storing) it first if absent,
    under the entry's lock (:func:`take_lock`, at most ``lock_timeout_s`` of waiting).

    Returns (model, report, path, reused). A damaged cached file is moved aside
    (``<name>.damaged-<time>``) and refitted; a non-finite fit raises.
    """
    cache_dir = Path(cache_dir).expanduser()
    entry = cache_entry(config)
    path = cache_dir / f"constraint_model-{config_key(entry)}.pt"
    lock_path = path.with_suffix(".lock")
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        lock = open(lock_path, "a+")
    except OSError as error:
        if path.is_file():  # a read-only model store (no lock can be taken there): read it, never refit
            model, _, report = load_constraint_model(path, expected_config=entry)
            log.info("constraint model reused from %s (the cache cannot be written: %s)", path, error.strerror)
            return model, report, path, True
        raise CacheDirError(
            f"the constraint-model cache {cache_dir} cannot be used ({type(error).__name__}: {error.strerror or error}"
            f"{'' if error.filename is None else ', ' + str(error.filename)}); set safety.model.cache_dir (or "
            "SAFE_TORCHRL_CACHE) to a directory this user can write") from None
    with lock:
        take_lock(lock, lock_path, lock_timeout_s)  # a second job of a sweep waits here, then reuses
        if path.exists():
            try:
                model, _, report = load_constraint_model(path, expected_config=entry)
                log.info("constraint model reused from %s", path)
                return model, report, path, True
            except DamagedModelFile as error:
                aside = path.with_name(f"{path.name}.damaged-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
                os.replace(path, aside)
                log.warning("%s; moved it to %s and refitting", error, aside)
        model, report = fit()
        check_finite(model, report, "the fit")
        try:
            save_constraint_model(path, model, entry, report)
            log.info("constraint model fitted and stored in %s", path)
        except SaveError as error:  # the cache is a convenience: the run goes on with the model it fitted
            log.warning("%s; the fitted model is used but not cached (the next run with this config fits again)",
                        error)
        return model, report, path, False
