"""The authors' Ornstein-Uhlenbeck exploration noise, one env step per process step.

Per env and action dimension, from x = 0 at the start of every episode:

    x <- x + theta * (mu - x) + sigma * N(0, 1)        (dt = 1 per env step)

and the executed action is ``clip(action + x, low, high)``. TorchRL's
``OrnsteinUhlenbeckProcessModule`` integrates with ``dt = 1e-2`` and anneals sigma
within each trajectory, so its noise is ~10x smaller over the first steps of an
episode (std 0.07 against 0.7 at step 1), which is where unsafe-init agents overlap.

The step-t std from a reset is sigma * sqrt((1 - (1 - theta)^(2t)) / (1 - (1 - theta)^2)),
stationary sigma / sqrt(2 theta - theta^2) (1.33 for theta 0.15, sigma 0.7).
Sigma is annealed linearly from ``sigma_init`` to ``sigma_end`` over training by
:meth:`OrnsteinUhlenbeckNoise.anneal` (once per training iteration, from the
iteration index: no accumulated rounding).

The process state is a buffer of the module, one value per (env, agent, dim) of
the batch it is called on; it restarts from zero where ``is_init`` is set
(TorchRL's ``InitTracker``) and whenever the batch shape changes.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from safe_torchrl import keys


def ou_step_std(t: int, theta: float, sigma: float) -> float:
    """Closed-form std of the process ``t`` steps after a reset at 0 (t >= 1)."""
    decay = (1.0 - theta) ** 2
    return sigma * math.sqrt((1.0 - decay**t) / (1.0 - decay))


def linear_schedule(start: float, end: float, index: int, count: int) -> float:
    """``start`` at index 0, ``end`` at index ``count - 1`` and after, linear between (a
    schedule of one step stays at ``start``)."""
    if count <= 1:
        return start
    return start + (end - start) * min(index, count - 1) / (count - 1)


class OrnsteinUhlenbeckNoise(TensorDictModuleBase):
    """Add the authors' OU noise to ``action_key`` and clip to ``[low, high]``.

    Args:
        theta, mu: the process's mean reversion and mean (the paper: 0.15, 0).
        sigma_init, sigma_end: sigma at the first and last annealing step.
        annealing_steps: how many :meth:`anneal` indices the schedule spans
            (the trainer uses its number of iterations).
        low, high: the action box the noisy action is clipped to.
        is_init_key: TorchRL ``InitTracker``'s flag; the process restarts there.
        noise_key: where the noise (before clipping) is written, for telemetry.

    The noise is off under ``ExplorationType.DETERMINISTIC`` / ``MEAN`` / ``MODE``,
    like TorchRL's exploration modules. Draws come from torch's global generator.
    """

    def __init__(self, *, theta: float = 0.15, mu: float = 0.0, sigma_init: float = 0.7, sigma_end: float = 0.05,
                 annealing_steps: int = 1, low: float = -1.0, high: float = 1.0, action_key=keys.ACTION,
                 is_init_key="is_init", noise_key=keys.EXPLORATION_NOISE, device=None, spec=None):
        super().__init__()
        if spec is not None:  # TorchRL's convention: the bounds from a (bounded) action spec
            space_low, space_high = spec.space.low, spec.space.high
            if not (torch.all(space_low == space_low.flatten()[0]) and torch.all(space_high == space_high.flatten()[0])):
                raise ValueError("OrnsteinUhlenbeckNoise: the spec's bounds differ per dimension; give low= and high=")
            low, high = float(space_low.flatten()[0]), float(space_high.flatten()[0])
        if not 0 < theta <= 1:
            raise ValueError(f"OrnsteinUhlenbeckNoise: theta={theta}; it must be in (0, 1] (dt = 1 per step).")
        if not (math.isfinite(sigma_init) and math.isfinite(sigma_end)) or min(sigma_init, sigma_end) < 0:
            raise ValueError(f"OrnsteinUhlenbeckNoise: sigma_init={sigma_init}, sigma_end={sigma_end}; "
                             "both must be finite and >= 0.")
        if annealing_steps < 1:
            raise ValueError(f"OrnsteinUhlenbeckNoise: annealing_steps={annealing_steps}; it must be >= 1.")
        if not low < high:
            raise ValueError(f"OrnsteinUhlenbeckNoise: the action box low={low}, high={high} is empty.")
        self.theta, self.mu = float(theta), float(mu)
        self.sigma_init, self.sigma_end = float(sigma_init), float(sigma_end)
        self.annealing_steps = int(annealing_steps)
        self.low, self.high = float(low), float(high)
        self.action_key, self.is_init_key, self.noise_key = action_key, is_init_key, noise_key
        self.in_keys = [action_key, is_init_key]
        self.out_keys = [action_key, noise_key]
        self.sigma = self.sigma_init
        self.steps_done = 0  # the annealing index of the current sigma
        # On the policy's device: a TorchRL collector deep-copies a policy with a buffer on another
        # device, and the copy would never see anneal().
        self.register_buffer("state", torch.zeros(0, device=device), persistent=True)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        saved = state_dict.get(prefix + "state")
        if saved is not None and saved.shape != self.state.shape:  # the process is sized on first use
            self.state = torch.empty_like(saved, device=self.state.device)  # (same layout as the saved one)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def anneal(self, index: int) -> float:
        """Set sigma for annealing step ``index`` (0-based) and return it."""
        self.steps_done = int(index)
        self.sigma = linear_schedule(self.sigma_init, self.sigma_end, index, self.annealing_steps)
        return self.sigma

    def step(self, frames: int = 1) -> None:
        """TorchRL's exploration-module convention: advance the schedule by ``frames`` annealing
        steps (``annealing_steps`` is then counted in whatever unit the caller steps by: the
        trainer calls :meth:`anneal` once per iteration; a frame-counting loop sets
        ``annealing_steps`` in frames and calls ``step(batch.numel())``)."""
        self.anneal(self.steps_done + int(frames))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        action = tensordict.get(self.action_key)
        if self.state.shape != action.shape:
            self.state = torch.zeros_like(action)
        is_init = tensordict.get(self.is_init_key, None)
        state = self.state
        if is_init is not None:  # [*B, 1] -> broadcast over agents and dims
            restart = is_init.reshape(*is_init.shape[:-1], *([1] * (action.ndim - is_init.ndim + 1)))
            state = torch.where(restart, torch.zeros_like(state), state)  # (randn_like below follows its layout)
        state = state + self.theta * (self.mu - state) + self.sigma * torch.randn_like(state)
        self.state = state
        tensordict.set(self.noise_key, state)
        tensordict.set(self.action_key, (action + state).clamp(self.low, self.high))
        return tensordict
