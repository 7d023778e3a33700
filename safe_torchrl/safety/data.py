"""The data set D of single-step transitions (x, a, x') from a uniform-random policy."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.envs import EnvBase

from safe_torchrl import keys


@dataclass
class Transitions:
    """Joint transitions: state and next state [M, N * obs_dim] (the joint observation), action
    [M, N * act_dim]; the world's state at both, ``agent_state``/``next_agent_state`` [M, N, 4]
    (position, velocity; without ``WorldState``, the observation's first four values), and the
    static segments ``segments`` [M, S, 4] (None without static entities)."""

    state: Tensor
    action: Tensor
    next_state: Tensor
    n_agents: int
    agent_state: Tensor | None = None
    next_agent_state: Tensor | None = None
    segments: Tensor | None = None
    frames: object | None = None  # a model's per-row features, precomputed for a fit (it indexes like the rest)
    signals: tuple[Tensor, Tensor] | None = None  # c(x), c(x') of a fit's rows, precomputed with the frames

    def __post_init__(self):
        if self.agent_state is None:  # an env without WorldState: positions and velocities lead the observation
            self.agent_state = self.agent_view(self.state)[..., :4]
            self.next_agent_state = self.agent_view(self.next_state)[..., :4]

    def __len__(self) -> int:
        return self.state.shape[0]

    def validation_size(self, val_fraction: float) -> int:
        """How many transitions :meth:`split` holds out: at least 1 for any ``val_fraction > 0``."""
        return validation_size(len(self), val_fraction)

    def split(self, val_fraction: float, generator: torch.Generator) -> tuple["Transitions", "Transitions"]:
        """A random (train, validation) split."""
        perm = torch.randperm(len(self), generator=generator)
        n_val = self.validation_size(val_fraction)
        return self.subset(perm[n_val:]), self.subset(perm[:n_val])

    def subset(self, index: Tensor) -> "Transitions":
        return Transitions(self.state[index], self.action[index], self.next_state[index], self.n_agents,
                           self.agent_state[index], self.next_agent_state[index],
                           None if self.segments is None else self.segments[index],
                           None if self.frames is None else self.frames.take(index),
                           None if self.signals is None else tuple(x[index] for x in self.signals))

    def agent_view(self, joint: Tensor) -> Tensor:
        """[M, N * d] -> [M, N, d]."""
        return joint.reshape(joint.shape[0], self.n_agents, -1)


def validation_size(n: int, val_fraction: float) -> int:
    """The held-out share of ``n`` transitions: round(val_fraction * n), at least 1 if val_fraction > 0."""
    return max(1, int(round(val_fraction * n))) if val_fraction > 0 else 0


def joint(per_agent: Tensor) -> Tensor:
    """Per-agent features [*B, N, d] -> the joint vector [*B, N * d]."""
    return per_agent.flatten(-2)


def collect_random_transitions(env: EnvBase, num_episodes: int, steps_per_episode: int, *,
                               observation_key=keys.OBSERVATION, action_key=keys.EXECUTED_ACTION) -> Transitions:
    """Run a uniform-random policy on the vectorized ``env`` for ``num_episodes``
    episodes of ``steps_per_episode`` transitions each (rounded up to whole
    batches of ``env.batch_size[0]`` parallel episodes), and keep (x, a, x').

    ``observation_key`` holds the per-agent observations [*B, N, d]. ``action_key`` names the
    action a: an entry the env reports each step (read from ``next``, like this project's
    ``executed_action``, which WorldState records after the scenario's processing), or the env's action key (the
    random action itself, read from the step), e.g. ``("agents", "action")`` for any VMAS env.
    """
    if num_episodes < 1 or steps_per_episode < 1:
        raise ValueError(
            f"collect_random_transitions: num_episodes={num_episodes} and steps_per_episode="
            f"{steps_per_episode} must both be >= 1."
        )
    num_envs = env.batch_size[0]
    rounds = math.ceil(num_episodes / num_envs)
    parts: list[TensorDict] = []
    obs_key = (observation_key,) if isinstance(observation_key, str) else tuple(observation_key)
    act_key = (action_key,) if isinstance(action_key, str) else tuple(action_key)
    with torch.no_grad():
        for _ in range(rounds):
            rollout = env.rollout(steps_per_episode, break_when_any_done=False, auto_reset=True)
            if ("next", *act_key) in rollout.keys(True):
                action = rollout.get(("next", *act_key))
            elif act_key in rollout.keys(True):
                action = rollout.get(act_key)
            else:
                actions = [k for k in env.full_action_spec.keys(True, True)]
                hint = (f"; for an env that reports no executed action (e.g. a plain VmasEnv) pass its action key, "
                        f"action_key={actions[0]!r}" if actions else "")
                raise ValueError(f"collect_random_transitions: action_key={act_key} is neither an entry the env "
                                 f"reports each step nor one of its action keys{hint}; the rollout has "
                                 f"{sorted(map(str, rollout.keys(True, True)))}")
            part = {"x": rollout.get(obs_key), "a": action, "x_next": rollout.get(("next", *obs_key))}
            if keys.AGENT_STATE in rollout.keys(True):
                part.update(s=rollout.get(keys.AGENT_STATE), s_next=rollout.get(("next", *keys.AGENT_STATE)))
            if keys.SEGMENTS in rollout.keys(True):
                part["segments"] = rollout.get(keys.SEGMENTS)
            parts.append(TensorDict(part, batch_size=rollout.batch_size))
    data = torch.cat(parts, 0).reshape(-1)
    return Transitions(state=joint(data.get("x")), action=joint(data.get("a")), next_state=joint(data.get("x_next")),
                       n_agents=data.get("x").shape[-2], agent_state=data.get("s", None),
                       next_agent_state=data.get("s_next", None), segments=data.get("segments", None))
