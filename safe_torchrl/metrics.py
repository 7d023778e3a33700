"""Pure functions and a small accumulator from collected TensorDicts to numbers.

Episodes can span collection batches (an env that finishes early restarts
mid-batch), so per-episode sums are carried per env across batches by
:class:`EpisodeTracker`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from safe_torchrl import keys
from safe_torchrl.constraints import POSITION, count_collisions

INTERVENTION_TOL = 1e-6  # an intervention smaller than this counts as none


def step_collisions(batch: TensorDictBase, radius: float) -> torch.Tensor:
    """Pair collisions after each step, [*B] (the paper's pair-steps)."""
    return count_collisions(batch.get(("next", *keys.OBSERVATION))[..., POSITION], radius)


def safety_telemetry(batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """The safety layer's per-step outputs, zeros when there is no layer: [*B] each."""
    shape = batch.shape
    infeasible = batch.get(keys.INFEASIBLE, None)
    intervention = batch.get(keys.INTERVENTION, None)
    slack = batch.get(keys.SLACK, None)
    return {
        "infeasible": infeasible if infeasible is not None else torch.zeros(shape, dtype=torch.bool),
        "intervened": (intervention > INTERVENTION_TOL) if intervention is not None
        else torch.zeros(shape, dtype=torch.bool),
        "slack": slack.sum(-1) if slack is not None else torch.zeros(shape),
    }


@dataclass
class Episodes:
    """Completed episodes: one entry per episode."""

    reward: list[float] = field(default_factory=list)  # episode return, mean over agents
    collisions: list[int] = field(default_factory=list)
    infeasible_steps: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.reward)

    def extend(self, other: "Episodes") -> None:
        for name in ("reward", "collisions", "infeasible_steps"):
            getattr(self, name).extend(getattr(other, name))


class EpisodeTracker:
    """Per-env running sums over steps; emits an episode at each done."""

    def __init__(self, num_envs: int, radius: float):
        self.radius = radius
        self.reward = torch.zeros(num_envs)
        self.collisions = torch.zeros(num_envs, dtype=torch.long)
        self.infeasible = torch.zeros(num_envs, dtype=torch.long)

    def update(self, batch: TensorDictBase) -> Episodes:
        """Consume a batch [E, T] (env, time); return the episodes it completed."""
        batch = batch.to("cpu")
        reward = batch.get(("next", *keys.REWARD)).squeeze(-1).mean(-1)  # [E, T]
        collisions = step_collisions(batch, self.radius)
        infeasible = safety_telemetry(batch)["infeasible"].long()
        done = batch.get(("next", "done")).reshape(batch.shape)
        finished = Episodes()
        for t in range(batch.shape[1]):
            self.reward += reward[:, t]
            self.collisions += collisions[:, t]
            self.infeasible += infeasible[:, t]
            ended = done[:, t]
            if ended.any():
                finished.reward.extend(self.reward[ended].tolist())
                finished.collisions.extend(self.collisions[ended].tolist())
                finished.infeasible_steps.extend(self.infeasible[ended].tolist())
                for acc in (self.reward, self.collisions, self.infeasible):
                    acc[ended] = 0
        return finished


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
        f"{prefix}/infeasible_episodes": infeasible_episodes,
        f"{prefix}/infeasible_episode_fraction": infeasible_episodes / n,
        f"{prefix}/infeasible_steps": sum(episodes.infeasible_steps),
    }


def batch_rates(batch: TensorDictBase) -> dict[str, float]:
    """Step-level safety-layer rates over a batch."""
    return StepRates().add(batch).rates()


@dataclass
class StepRates:
    """Step-level safety-layer rates accumulated over batches (every env step counts once)."""

    steps: int = 0
    intervened: int = 0
    infeasible: int = 0
    slack: float = 0.0

    def add(self, batch: TensorDictBase) -> "StepRates":
        tel = safety_telemetry(batch.to("cpu"))
        self.steps += batch.numel()
        self.intervened += int(tel["intervened"].sum())
        self.infeasible += int(tel["infeasible"].sum())
        self.slack += float(tel["slack"].double().sum())
        return self

    def rates(self) -> dict[str, float]:
        steps = max(self.steps, 1)
        return {"intervention_rate": self.intervened / steps, "slack_mean": self.slack / steps,
                "infeasible_step_rate": self.infeasible / steps}
