"""Pure functions and a small accumulator from collected TensorDicts to numbers.

Episodes can span collection batches (an env that finishes early restarts
mid-batch), so per-episode sums are carried per env across batches by
:class:`EpisodeTracker`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict import TensorDictBase
from torch import Tensor

from safe_torchrl import keys
from safe_torchrl.constraints import POSITION, colliding_pairs

INTERVENTION_TOL = 1e-6  # an intervention smaller than this counts as none


def safety_telemetry(batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """The safety layer's per-step outputs, zeros when there is no layer: [*B] each. A layer in
    the policy writes them beside the action; one in the env (``SafetyTransform``) into ``next``,
    and a collector then also carries them to the root of the step after (the previous step's
    values there): ``next`` wins when it is present."""
    shape = batch.shape
    in_env = ("next", *keys.INTERVENTION) in batch.keys(True)

    def get(key):
        return batch.get(("next", *key) if in_env else key, None)

    infeasible, intervention, slack = get(keys.INFEASIBLE), get(keys.INTERVENTION), get(keys.SLACK)
    return {
        "infeasible": infeasible if infeasible is not None else torch.zeros(shape, dtype=torch.bool),
        "intervened": (intervention > INTERVENTION_TOL) if intervention is not None
        else torch.zeros(shape, dtype=torch.bool),
        "slack": slack.sum(-1) if slack is not None else torch.zeros(shape),
        "intervention": intervention if intervention is not None else torch.zeros(shape),
    }


@dataclass
class Episodes:
    """Completed episodes: one entry per episode."""

    reward: list[float] = field(default_factory=list)  # episode return, mean over agents
    collisions: list[int] = field(default_factory=list)
    # pair-steps of pairs that overlapped at reset, until that pair first separated
    collisions_inherited: list[int] = field(default_factory=list)
    infeasible_steps: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.reward)

    def extend(self, other: "Episodes") -> None:
        for name in ("reward", "collisions", "collisions_inherited", "infeasible_steps"):
            getattr(self, name).extend(getattr(other, name))


class EpisodeTracker:
    """Per-env running sums over steps; emits an episode at each done.

    Collisions are split by pair: a pair that overlaps at the episode's first state is
    *inherited* until it first separates (no layer can undo an overlap in one step at a
    speed cap of 0.2); every other collision pair-step is *new*.
    """

    def __init__(self, num_envs: int, radius: float, positions: Callable[[Tensor], Tensor] | None = None):
        """``positions`` maps per-agent observations to positions [*B, N, 2] (e.g. a constraint's
        ``positions``); by default they are the observation's first two values."""
        self.radius = radius
        self.positions = positions or (lambda observation: observation[..., POSITION])
        self.reward = torch.zeros(num_envs)
        self.collisions = torch.zeros(num_envs, dtype=torch.long)
        self.inherited = torch.zeros(num_envs, dtype=torch.long)
        self.infeasible = torch.zeros(num_envs, dtype=torch.long)
        self.starting = torch.ones(num_envs, dtype=torch.bool)  # the next step opens an episode
        self.overlap = None  # [E, P]: pairs still in their reset overlap

    _STATE = ("reward", "collisions", "inherited", "infeasible", "starting", "overlap")

    def state_dict(self) -> dict:
        """The in-flight sums of episodes not yet finished (for a checkpoint)."""
        return {name: getattr(self, name) for name in self._STATE}

    def load_state_dict(self, state: dict) -> None:
        for name in self._STATE:
            setattr(self, name, state[name])

    def update(self, batch: TensorDictBase, mask: Tensor | None = None) -> Episodes:
        """Consume a batch [E, T] (env, time); return the episodes it completed.

        ``mask`` [E, T] bool (default: every step): only these steps count; an env whose
        later steps are masked out emits nothing for them (see :func:`first_episode_mask`)."""
        batch = batch.to("cpu")
        reward = batch.get(("next", *keys.REWARD)).squeeze(-1).mean(-1)  # [E, T]
        before = colliding_pairs(self.positions(batch.get(keys.OBSERVATION)), self.radius)  # [E, T, P]
        after = colliding_pairs(self.positions(batch.get(("next", *keys.OBSERVATION))), self.radius)
        infeasible = safety_telemetry(batch)["infeasible"].long()
        done = batch.get(("next", "done")).reshape(batch.shape)
        if mask is not None:
            mask = mask.to("cpu")
            reward, infeasible, done = reward * mask, infeasible * mask, done & mask
            before, after = before & mask[..., None], after & mask[..., None]
        if self.overlap is None:
            self.overlap = torch.zeros_like(before[:, 0])
        finished = Episodes()
        for t in range(batch.shape[1]):
            self.overlap = torch.where(self.starting[:, None], before[:, t], self.overlap)
            self.starting[:] = False
            self.overlap &= after[:, t]  # a pair leaves its reset overlap for good once it separates
            self.reward += reward[:, t]
            self.collisions += after[:, t].sum(-1)
            self.inherited += self.overlap.sum(-1)
            self.infeasible += infeasible[:, t]
            ended = done[:, t]
            if ended.any():
                finished.reward.extend(self.reward[ended].tolist())
                finished.collisions.extend(self.collisions[ended].tolist())
                finished.collisions_inherited.extend(self.inherited[ended].tolist())
                finished.infeasible_steps.extend(self.infeasible[ended].tolist())
                for acc in (self.reward, self.collisions, self.inherited, self.infeasible):
                    acc[ended] = 0
                self.starting |= ended
        return finished


def first_episode_mask(rollout: TensorDictBase) -> Tensor:
    """[E, T] bool: the steps of each env's first episode in a rollout [E, T] (up to and
    including its first done). A rollout that goes on after an env is done restarts that env;
    masking the rest counts each env as exactly one episode, whatever its length."""
    done = rollout.get(("next", "done")).reshape(rollout.shape).to("cpu").long()
    return (done.cumsum(1) - done) == 0


def summarize(episodes: Episodes, prefix: str) -> dict[str, float]:
    """Scalar metrics over a set of completed episodes."""
    n = len(episodes)
    if n == 0:
        return {f"{prefix}/episodes": 0}
    infeasible_episodes = sum(s > 0 for s in episodes.infeasible_steps)
    return {
        f"{prefix}/episodes": n,
        f"{prefix}/reward_mean": sum(episodes.reward) / n,
        f"{prefix}/collisions_total": sum(episodes.collisions),
        f"{prefix}/collisions_per_episode": sum(episodes.collisions) / n,
        f"{prefix}/collisions_inherited": sum(episodes.collisions_inherited),
        f"{prefix}/collisions_new": sum(episodes.collisions) - sum(episodes.collisions_inherited),
        f"{prefix}/infeasible_episodes": infeasible_episodes,
        f"{prefix}/infeasible_episode_fraction": infeasible_episodes / n,
        f"{prefix}/infeasible_steps": sum(episodes.infeasible_steps),
    }


@dataclass
class StepRates:
    """Step-level safety-layer rates accumulated over batches (every env step counts once)."""

    steps: int = 0
    intervened: int = 0
    infeasible: int = 0
    slack: float = 0.0
    intervention: float = 0.0  # sum of ||safe - raw|| over steps

    def add(self, batch: TensorDictBase) -> "StepRates":
        tel = safety_telemetry(batch.to("cpu"))
        self.steps += batch.numel()
        self.intervened += int(tel["intervened"].sum())
        self.infeasible += int(tel["infeasible"].sum())
        self.slack += float(tel["slack"].double().sum())
        self.intervention += float(tel["intervention"].double().sum())
        return self

    def merge(self, other: "StepRates") -> "StepRates":
        """Add another accumulator's counts (e.g. one batch's) to this one."""
        self.steps += other.steps
        self.intervened += other.intervened
        self.infeasible += other.infeasible
        self.slack += other.slack
        self.intervention += other.intervention
        return self

    def rates(self) -> dict[str, float]:
        steps = max(self.steps, 1)
        return {"intervention_rate": self.intervened / steps, "intervention_mean": self.intervention / steps,
                "slack_mean": self.slack / steps, "infeasible_step_rate": self.infeasible / steps}
