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
from safe_torchrl.collisions import ContactCounter
from safe_torchrl.constraints import POSITION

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
    """Completed episodes: one entry per episode. ``collisions`` and ``collisions_inherited`` are
    the agent-agent counts (pair-steps); ``by_kind`` has, per counted kind, (total, inherited)."""

    reward: list[float] = field(default_factory=list)  # episode return, mean over agents
    collisions: list[int] = field(default_factory=list)
    # pair-steps of pairs that overlapped at reset, until that pair first separated
    collisions_inherited: list[int] = field(default_factory=list)
    infeasible_steps: list[int] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)  # the episode's length (< 0: unknown, from before they were kept)
    by_kind: dict[str, tuple[list[int], list[int]]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.reward)

    def extend(self, other: "Episodes") -> None:
        for name in ("reward", "collisions", "collisions_inherited", "infeasible_steps", "steps"):
            getattr(self, name).extend(getattr(other, name))
        for kind, (total, inherited) in other.by_kind.items():
            mine = self.by_kind.setdefault(kind, ([], []))
            mine[0].extend(total)
            mine[1].extend(inherited)


class EpisodeTracker:
    """Per-env running sums over steps; emits an episode at each done.

    Collisions are counted per kind (:class:`~safe_torchrl.collisions.ContactCounter`) and split
    by body pair: a pair in contact at the episode's first state is *inherited* until it first
    separates (no layer can undo an overlap in one step at a speed cap of 0.2); every other
    contact step is *new*.
    """

    def __init__(self, num_envs: int, radius: float | None = None, positions: Callable[[Tensor], Tensor] | None = None,
                 *, contacts: ContactCounter | None = None):
        """``contacts`` gives the contacts per kind of a step (default: agent-agent only, at
        ``radius``, with ``positions`` mapping per-agent observations to positions [*B, N, 2]; by
        default the observation's first two values)."""
        if contacts is None:
            read = positions or (lambda observation: observation[..., POSITION])
            contacts = ContactCounter([radius], positions=lambda td: read(td.get(keys.OBSERVATION)))
        self.contacts = contacts
        self.reward = torch.zeros(num_envs)
        self.infeasible = torch.zeros(num_envs, dtype=torch.long)
        self.steps = torch.zeros(num_envs, dtype=torch.long)
        self.starting = torch.ones(num_envs, dtype=torch.bool)  # the next step opens an episode
        self.kinds = {kind: {"collisions": torch.zeros(num_envs, dtype=torch.long),
                             "inherited": torch.zeros(num_envs, dtype=torch.long),
                             "overlap": None}  # [E, P]: pairs still in their reset overlap
                      for kind in contacts.kinds}

    def state_dict(self) -> dict:
        """The in-flight sums of episodes not yet finished (for a checkpoint)."""
        return {"reward": self.reward, "infeasible": self.infeasible, "steps": self.steps, "starting": self.starting,
                "kinds": {kind: dict(sums) for kind, sums in self.kinds.items()}}

    def load_state_dict(self, state: dict) -> None:
        if "kinds" not in state:  # a checkpoint from before the per-kind counts: agent-agent only
            state = {**state, "kinds": {"agent_agent": {n: state[n] for n in ("collisions", "inherited", "overlap")}}}
        self.reward, self.infeasible, self.starting = state["reward"], state["infeasible"], state["starting"]
        # absent before episode lengths: an episode in flight then ends with a negative (unknown) length
        self.steps = state.get("steps", torch.full_like(self.infeasible, -2 ** 40))
        for kind, sums in state["kinds"].items():
            self.kinds[kind] = dict(sums)

    def update(self, batch: TensorDictBase, mask: Tensor | None = None) -> Episodes:
        """Consume a batch [E, T] (env, time); return the episodes it completed.

        ``mask`` [E, T] bool (default: every step): only these steps count; an env whose
        later steps are masked out emits nothing for them (see :func:`first_episode_mask`)."""
        batch = batch.to("cpu")
        reward = batch.get(("next", *keys.REWARD)).squeeze(-1).mean(-1)  # [E, T]
        before, after = self.contacts(batch), self.contacts(batch.get("next"))  # {kind: [E, T, P]}
        infeasible = safety_telemetry(batch)["infeasible"].long()
        done = batch.get(("next", "done")).reshape(batch.shape)
        counted = torch.ones(batch.shape, dtype=torch.bool) if mask is None else mask.to("cpu")
        if mask is not None:
            mask = counted
            reward, infeasible, done = reward * mask, infeasible * mask, done & mask
            before = {k: v & mask[..., None] for k, v in before.items()}
            after = {k: v & mask[..., None] for k, v in after.items()}
        for kind, sums in self.kinds.items():
            if sums["overlap"] is None:
                sums["overlap"] = torch.zeros_like(before[kind][:, 0])
        finished = Episodes(by_kind={kind: ([], []) for kind in self.kinds})
        for t in range(batch.shape[1]):
            for kind, sums in self.kinds.items():
                overlap = torch.where(self.starting[:, None], before[kind][:, t], sums["overlap"])
                overlap &= after[kind][:, t]  # a pair leaves its reset overlap for good once it separates
                sums["overlap"] = overlap
                sums["collisions"] += after[kind][:, t].sum(-1)
                sums["inherited"] += overlap.sum(-1)
            self.starting &= ~counted[:, t]  # a step outside the mask opens nothing: the next counted one does
            self.reward += reward[:, t]
            self.infeasible += infeasible[:, t]
            self.steps += counted[:, t]
            ended = done[:, t]
            if ended.any():
                finished.reward.extend(self.reward[ended].tolist())
                finished.infeasible_steps.extend(self.infeasible[ended].tolist())
                finished.steps.extend(self.steps[ended].tolist())
                for kind, sums in self.kinds.items():
                    finished.by_kind[kind][0].extend(sums["collisions"][ended].tolist())
                    finished.by_kind[kind][1].extend(sums["inherited"][ended].tolist())
                    sums["collisions"][ended] = 0
                    sums["inherited"][ended] = 0
                pair = finished.by_kind.get("agent_agent")
                count = int(ended.sum())
                finished.collisions.extend(self.collisions_of(pair, 0, count))
                finished.collisions_inherited.extend(self.collisions_of(pair, 1, count))
                for acc in (self.reward, self.infeasible, self.steps):
                    acc[ended] = 0
                self.starting |= ended
        return finished

    @staticmethod
    def collisions_of(pair, which: int, count: int) -> list[int]:
        """The last ``count`` agent-agent totals (which=0) or inherited counts (1); zeros without agent pairs."""
        return pair[which][-count:] if pair is not None else [0] * count


def collected_steps(batch: TensorDictBase) -> TensorDictBase:
    """The steps of a collected batch that count: those of ``keys.COLLECTED`` (``collection=episodes``:
    each env's first episode), as a flat batch; the whole batch where there is no mask."""
    mask = batch.get(keys.COLLECTED, None)
    return batch if mask is None else batch[mask.to(batch.device)]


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
        # lengths are unknown (< 0) for the episodes of a run resumed from before they were recorded
        **({f"{prefix}/episode_steps_mean": sum(episodes.steps) / n}
           if len(episodes.steps) == n and min(episodes.steps) >= 0 else {}),
        **{f"{prefix}/collisions/{kind}/{name}": value for kind, (total, inherited) in episodes.by_kind.items()
           for name, value in (("total", sum(total)), ("new", sum(total) - sum(inherited)),
                               ("inherited", sum(inherited)))},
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
