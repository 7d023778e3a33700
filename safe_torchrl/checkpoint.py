"""Checkpoints: everything a training run needs to continue exactly, written atomically.

A checkpoint is taken at an iteration boundary (after the iteration's updates). What
the future of a run depends on, and where it is kept:

- networks, their target copies, both optimizers, the exploration process's state and
  the replay buffer: their ``state_dict``s;
- every random stream (torch, numpy, random, VMAS): :func:`rng_to_tensors`;
- the env's state: VMAS's world (every entity's position, velocity, rotation, and the
  tensors a scenario keeps on itself, its entities and their controllers) and what
  the env last returned (the observation, step count, ``is_init``...), which is what a
  TorchRL collector carries into its next step. :class:`EnvSnapshot`, a transform at
  the end of the env's chain, records the latter as the env runs (no collector
  internals) and puts both back on the first reset after :meth:`EnvSnapshot.restore`;
  an episode that had restarted early therefore continues mid-episode, as it would have;
- the trainer's own counters (iteration, metric history, in-flight episode sums).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Transform

from safe_torchrl.atomic import atomic_write
from safe_torchrl.errors import SafeTorchRLError


CHECKPOINT = "checkpoint.pt"
FORMAT_VERSION = 1


class CheckpointError(SafeTorchRLError, RuntimeError):
    """A checkpoint that cannot be resumed from (missing, damaged, or of another run)."""


class EnvSnapshot(Transform):
    """Records what the env last returned; on request, restores a saved env state at the next reset."""

    def __init__(self):
        super().__init__()
        self.current: TensorDictBase | None = None
        self._pending: dict | None = None

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.current = next_tensordict.clone()
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._pending is not None:
            self._put_back(self._pending)
            carried = TensorDict.from_dict(self._pending["carried"], batch_size=tensordict_reset.batch_size)
            tensordict_reset.update(carried.select(*tensordict_reset.keys(True, True), strict=False))
            self._pending = None
            self.current = tensordict_reset.clone()
            return tensordict_reset
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if self.current is None or mask is None:
            self.current = tensordict_reset.clone()
        else:
            mask = mask.reshape(self.current.batch_size)
            self.current[mask] = tensordict_reset[mask].select(*self.current.keys(True, True), strict=False)
        return tensordict_reset

    def _world(self):
        return self.parent.base_env._env.world

    def state(self) -> dict:
        """The env's state now: the world's entities and what the env last returned."""
        if self.current is None:
            raise RuntimeError("EnvSnapshot.state: the env has not been reset yet")
        world = self._world()
        entities = [{"pos": e.state.pos.clone(), "vel": e.state.vel.clone(), "rot": e.state.rot.clone(),
                     "ang_vel": e.state.ang_vel.clone()} for e in world.entities]
        extras = {f"{name}.{attr}": value for name, owner in self._owners().items()
                  for attr, value in _tensor_attributes(owner).items()}
        return {"entities": entities, "steps": self.parent.base_env._env.steps.clone(),
                "carried": self.current.to_dict(), "extras": extras}

    def _owners(self) -> dict:
        """The objects whose tensor attributes are a scenario's own state (goals, reward terms, a
        controller's integrators, delay queues): the scenario, every entity, every agent's controller."""
        vmas_env = self.parent.base_env._env
        owners = {"scenario": vmas_env.scenario, **{f"entity{i}": e for i, e in enumerate(vmas_env.world.entities)}}
        for i, agent in enumerate(vmas_env.world.agents):
            if getattr(agent, "controller", None) is not None:
                owners[f"controller{i}"] = agent.controller
        return owners

    def restore(self, state: dict) -> None:
        """Put ``state`` back at the next (full) reset, which then returns what the env returned then."""
        if len(state["entities"]) != len(self._world().entities):
            raise CheckpointError(f"the checkpoint's env has {len(state['entities'])} entities, this one "
                                  f"{len(self._world().entities)}")
        self._pending = state

    def _put_back(self, state: dict) -> None:
        for entity, saved in zip(self._world().entities, state["entities"]):
            entity.set_pos(saved["pos"], batch_index=None)
            entity.set_vel(saved["vel"], batch_index=None)
            entity.set_rot(saved["rot"], batch_index=None)
            entity.set_ang_vel(saved["ang_vel"], batch_index=None)
        self.parent.base_env._env.steps = state["steps"].clone()
        owners = self._owners()
        for path, value in state.get("extras", {}).items():  # absent in checkpoints from before the task seam
            name, _, attr = path.partition(".")
            setattr(owners[name], attr, [v.clone() for v in value] if isinstance(value, list) else value.clone())


def _tensor_attributes(owner) -> dict:
    """``owner``'s attributes that are tensors or lists of tensors, cloned."""
    out = {}
    for attr, value in vars(owner).items():
        if isinstance(value, torch.Tensor):
            out[attr] = value.clone()
        elif isinstance(value, list) and value and all(isinstance(v, torch.Tensor) for v in value):
            out[attr] = [v.clone() for v in value]
    return out


def rng_to_tensors(state: dict) -> dict:
    """:func:`safe_torchrl.seeding.get_rng_state` with numpy's arrays as tensors (loadable with
    ``weights_only=True``)."""
    def numpy_state(s):
        return [s[0], torch.from_numpy(s[1].astype(np.int64)), s[2], s[3], s[4]]

    vmas = state["vmas"]
    return {**state, "numpy": numpy_state(state["numpy"]), "vmas": [vmas[0], numpy_state(vmas[1]), vmas[2]]}


def rng_from_tensors(state: dict) -> dict:
    def numpy_state(s):
        return (s[0], s[1].numpy().astype(np.uint32), s[2], s[3], s[4])

    def random_state(s):
        return (s[0], tuple(s[1]), s[2])

    vmas = state["vmas"]
    return {**state, "numpy": numpy_state(state["numpy"]), "random": random_state(state["random"]),
            "vmas": [vmas[0], numpy_state(vmas[1]), random_state(vmas[2])]}


def save_checkpoint(run_dir: str | Path, payload: dict) -> Path:
    """Write ``run_dir/checkpoint.pt`` atomically: a temporary file in the same directory,
    flushed to disk, then renamed over the old one, so a kill at any moment leaves either
    the previous checkpoint or the new one, never half of one."""
    return atomic_write(Path(run_dir) / CHECKPOINT, lambda f: torch.save({"format": FORMAT_VERSION, **payload}, f))


def load_checkpoint(run_dir: str | Path) -> dict:
    """The checkpoint of ``run_dir``, or :class:`CheckpointError` naming the path and the reason."""
    path = Path(run_dir) / CHECKPOINT
    if not path.exists():
        if not (Path(run_dir) / "metrics.json").exists():
            raise CheckpointError(f"{run_dir} is not a run directory (no metrics.json, no {CHECKPOINT}); give the "
                                  "directory of a run that wrote checkpoint.pt")
        raise CheckpointError(f"{path} does not exist: the run wrote no checkpoint (checkpoint_every=0, or it "
                              f"stopped before its first iteration ended): there is nothing to resume; start it "
                              f"again in a new directory (or delete {run_dir} and start it there)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - every unreadable file is refused the same way
        raise CheckpointError(f"{path} ({path.stat().st_size} bytes) cannot be read ({type(error).__name__}): "
                              f"it is damaged or not a checkpoint; it was not resumed from") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_VERSION:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path} has format {found!r}, this code reads {FORMAT_VERSION}; it was not resumed from")
    return payload
