"""Constraint signals c(x) and the collision counter, read from observations.

The paper's constraints keep every agent away from every other one: for each
ordered pair (i, j), i != j (K = N(N-1) signals, each pair twice as in the
paper), the centre distance d_ij must stay >= margin. In the paper's form
c_j(x) <= C_j this is c_j = -d_ij and C_j = -margin.
"""
from __future__ import annotations

import functools
from typing import Protocol

import torch
from torch import Tensor

POSITION = slice(0, 2)  # where an agent's position sits in its observation


@functools.lru_cache(maxsize=None)
def ordered_pairs(n_agents: int) -> tuple[Tensor, Tensor]:
    """Indices (i, j) of all ordered pairs i != j, in row-major order (cached: do not modify)."""
    i, j = torch.meshgrid(torch.arange(n_agents), torch.arange(n_agents), indexing="ij")
    off_diagonal = i != j
    return i[off_diagonal], j[off_diagonal]


def pairwise_distances(positions: Tensor) -> Tensor:
    """Centre distance of every ordered pair: positions [*B, N, 2] -> [*B, N(N-1)]."""
    i, j = ordered_pairs(positions.shape[-2])
    i, j = i.to(positions.device), j.to(positions.device)
    return torch.linalg.vector_norm(positions[..., i, :] - positions[..., j, :], dim=-1)


def colliding_pairs(positions: Tensor, radius: float) -> Tensor:
    """Per unordered pair (i < j, row-major): centres closer than 2 * radius. [*B, N, 2] -> [*B, N(N-1)/2]."""
    n = positions.shape[-2]
    i, j = torch.triu_indices(n, n, offset=1, device=positions.device)
    distance = torch.linalg.vector_norm(positions[..., i, :] - positions[..., j, :], dim=-1)
    return distance < 2 * radius


def count_collisions(positions: Tensor, radius: float) -> Tensor:
    """Unordered pairs whose centres are closer than 2 * radius: [*B, N, 2] -> [*B] (int64).

    Summed over steps this is the paper's collision metric (pair-steps in collision).
    """
    return colliding_pairs(positions, radius).sum(-1)


class ConstraintSignals(Protocol):
    """What the safety layer needs of a constraint set, c_j(x) <= C_j, j = 1..K.

    Implement it for another task (another VMAS scenario, other constraints) and the
    layer, the data set and the fit work unchanged.
    """

    num_constraints: int

    def signal(self, observation: Tensor) -> Tensor:
        """c(x) [*B, K] from per-agent observations [*B, N, obs_dim]."""

    @property
    def bound(self) -> float | Tensor:
        """C, a float or a [K] tensor."""


class CollisionAvoidance:
    """The paper's constraint set: d_ij(x') >= margin for every ordered pair.

    ``signal(observation)`` gives c(x) = -d [*B, K] from per-agent observations
    [*B, N, obs_dim] (positions at ``position_slice``); ``bound`` is C = -margin.
    """

    def __init__(self, n_agents: int, margin: float = 0.33, *, agent_radius: float | None = None,
                 position_slice: slice = POSITION):
        if n_agents < 2:
            raise ValueError(f"CollisionAvoidance: n_agents={n_agents}; at least 2 agents are needed.")
        if agent_radius is not None and margin < 2 * agent_radius:
            raise ValueError(
                f"CollisionAvoidance: margin={margin} is below the collision distance 2 * radius = "
                f"{2 * agent_radius}; raise the margin to at least {2 * agent_radius}."
            )
        self.n_agents = n_agents
        self.margin = float(margin)
        self.position_slice = position_slice

    @property
    def num_constraints(self) -> int:
        return self.n_agents * (self.n_agents - 1)

    def positions(self, observation: Tensor) -> Tensor:
        return observation[..., self.position_slice]

    def signal(self, observation: Tensor) -> Tensor:
        """c(x) = -distance, [*B, K]."""
        return -pairwise_distances(self.positions(observation))

    @property
    def bound(self) -> float:
        """C = -margin (the same for every constraint)."""
        return -self.margin
