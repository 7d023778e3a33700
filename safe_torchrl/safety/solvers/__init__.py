"""Projection backends, one module each, loaded on first use.

Every backend module exposes ``solve(action, G, h, *, soft, rho, low, high)``
with the contract of :func:`safe_torchrl.safety.project`, except that ``low`` and
``high`` arrive already broadcast to [B, n] (or None) and inputs are validated.
"""
from __future__ import annotations

import importlib

_MODULES = {
    "batched": "safe_torchrl.safety.solvers.batched",
    "cvxpylayers": "safe_torchrl.safety.solvers.cvxpylayers",
}
SOLVER_NAMES = frozenset(_MODULES)


def get_solver(name: str):
    """The ``solve`` function of backend ``name``."""
    if name not in _MODULES:
        raise ValueError(f"unknown solver {name!r}; choose one of {sorted(_MODULES)}.")
    return importlib.import_module(_MODULES[name]).solve
