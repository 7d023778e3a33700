"""Every random stream a run draws from, seeded in one place and isolated where needed.

A run draws from four global streams: torch's default generator (networks,
exploration noise, replay sampling), numpy's and Python's ``random`` (libraries),
and VMAS's class-level state. VMAS runs every ``reset`` and ``step`` of *every*
VMAS env in the process on one shared (torch, numpy, random) triple,
``vmas.simulator.environment.Environment.vmas_random_state``, so building or
seeding any VMAS env (say, for the constraint-model fit) reseeds the resets and
disturbances of all the others.

:func:`seed_everything` seeds all four; :func:`rng_preserved` runs a block (the
fit, a test phase) on whatever streams it likes and puts all four back as they
were, so that what follows does not depend on whether the block ran.
"""
from __future__ import annotations

import contextlib
import random
from typing import Iterator

import numpy as np
import torch
from vmas.simulator.environment.environment import Environment


SEED_RANGE = 2**32  # numpy and VMAS take seeds in 0..2**32 - 1
TEST_SEED_OFFSET = 10_000


def test_seed(seed: int) -> int:
    """The test phase's seed: ``seed + 10000``, wrapped into the seed range, so that every
    valid run seed has a valid test seed (4294967295 + 10000 does not)."""
    return (seed + TEST_SEED_OFFSET) % SEED_RANGE


def _vmas_state() -> list:
    return Environment.vmas_random_state


def get_rng_state() -> dict:
    """A copy of every global stream's state (torch CPU and, once initialized, CUDA; numpy;
    random; VMAS)."""
    vmas = _vmas_state()
    return {
        "torch": torch.random.get_rng_state(),
        "torch_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
        "numpy": np.random.get_state(),
        "random": random.getstate(),
        "vmas": [vmas[0].clone(), vmas[1], vmas[2]],
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`get_rng_state` returned."""
    torch.random.set_rng_state(state["torch"])
    if state["torch_cuda"] is not None:
        torch.cuda.set_rng_state_all(state["torch_cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["random"])
    vmas = _vmas_state()
    vmas[0], vmas[1], vmas[2] = state["vmas"][0].clone(), state["vmas"][1], state["vmas"][2]


@contextlib.contextmanager
def rng_preserved() -> Iterator[None]:
    """Run the block, then put every global stream back as it was before it."""
    state = get_rng_state()
    try:
        yield
    finally:
        set_rng_state(state)


def seed_everything(seed: int) -> None:
    """Seed torch, numpy, random and VMAS's shared env state with ``seed``.

    VMAS's state gets what ``VmasEnv(seed=seed)`` would give it, so building the
    run's env with the same seed afterwards changes nothing.
    """
    if seed < 0:
        raise ValueError(f"seed_everything: seed={seed}; use a seed >= 0.")
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)
    vmas = _vmas_state()  # a copy of the freshly seeded states, as VMAS's own seed() leaves it
    vmas[0], vmas[1], vmas[2] = torch.random.get_rng_state(), np.random.get_state(), random.getstate()
