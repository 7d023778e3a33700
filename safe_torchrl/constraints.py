"""Constraint signals c(x) and the collision counter, read from observations.

The paper's constraints keep every agent away from every other one: for each
ordered pair (i, j), i != j (K = N(N-1) signals, each pair twice as in the
paper), the centre distance d_ij must stay >= margin. In the paper's form
c_j(x) <= C_j this is c_j = -d_ij and C_j = -margin.

For many agents, :class:`CollisionAvoidance` can keep rows for neighbours only (each
agent's ``k`` nearest, or pairs within ``radius``, or both) and each pair once
(``unordered``). The rows of an env then vary from step to step, so they come as
:class:`PairRows` of a fixed size K_max with inactive padding, and batches stay dense.
Collisions are always counted over all pairs (:func:`count_collisions`).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

POSITION = slice(0, 2)  # where an agent's position sits in its observation
VELOCITY = slice(2, 4)  # and its velocity (SafeNavigation's observation)


@functools.lru_cache(maxsize=None)
def unordered_pairs(n_agents: int) -> tuple[Tensor, Tensor]:
    """Indices (i, j) of all pairs i < j, in row-major order (cached: do not modify)."""
    i, j = torch.triu_indices(n_agents, n_agents, offset=1)
    return i, j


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


class PairRows(NamedTuple):
    """The pairs behind a batch's constraint rows: row k of an env is the pair (i[k], j[k]).

    ``i``, ``j`` (int64) and ``active`` (bool) are [*B, K_max], or [K] when every env has the
    same rows (``dense``: all pairs in :func:`ordered_pairs` / :func:`unordered_pairs` order,
    all active). ``index`` is each row's position in :func:`ordered_pairs` (what a per-pair
    model's networks are numbered by). Inactive rows are padding: the layer makes them
    ``0 <= 1``, always met.
    """

    i: Tensor
    j: Tensor
    active: Tensor
    index: Tensor
    dense: bool


@functools.lru_cache(maxsize=None)
def _dense_rows(n_agents: int, unordered: bool, device: torch.device) -> PairRows:
    """Every pair's rows (cached per device: the same for every batch; do not modify)."""
    i, j = (unordered_pairs if unordered else ordered_pairs)(n_agents)
    i, j = i.to(device), j.to(device)
    index = i * (n_agents - 1) + j - (j > i).long()  # the position of (i, j) in ordered_pairs(n)
    return PairRows(i, j, torch.ones_like(i, dtype=torch.bool), index, True)


class CollisionAvoidance:
    """The paper's constraint set: d_ij(x') >= margin for every ordered pair, or for neighbours.

    ``signal(observation)`` gives c(x) = -d [*B, K] from per-agent observations
    [*B, N, obs_dim] (positions at ``position_slice``); ``bound`` is C = -margin.

    Neighbour rows (beyond the paper): ``neighbours_k`` keeps, for each agent, the pairs with
    its ``k`` nearest others; ``neighbours_radius`` keeps pairs closer than ``radius``; both
    together keep the k nearest within the radius. ``unordered`` keeps each pair once (the
    paper has (i, j) and (j, i), the same distance twice). K_max (``num_constraints``) is
    N k with ``k`` (or N(N-1) / N(N-1)/2 without it); envs with fewer pairs get inactive rows.
    """

    def __init__(self, n_agents: int, margin: float = 0.33, *, agent_radius: float | None = None,
                 position_slice: slice = POSITION, neighbours_k: int | None = None,
                 neighbours_radius: float | None = None, unordered: bool = False):
        if n_agents < 2:
            raise ValueError(f"CollisionAvoidance: n_agents={n_agents}; at least 2 agents are needed.")
        try:
            usable = math.isfinite(float(margin)) and float(margin) >= 0
        except (TypeError, ValueError):
            usable = False
        if not usable:
            raise ValueError(f"CollisionAvoidance: margin={margin!r}; it must be a finite distance >= 0 (a negative or "
                             "NaN margin turns every row off).")
        if agent_radius is not None and margin < 2 * agent_radius:
            raise ValueError(
                f"CollisionAvoidance: margin={margin} is below the collision distance 2 * radius = "
                f"{2 * agent_radius}; raise the margin to at least {2 * agent_radius}."
            )
        if neighbours_k is not None and not 1 <= neighbours_k <= n_agents - 1:
            raise ValueError(f"CollisionAvoidance: neighbours_k={neighbours_k}; with {n_agents} agents it must be "
                             f"in 1..{n_agents - 1} (or None for every pair).")
        if neighbours_radius is not None and not neighbours_radius > margin:
            raise ValueError(f"CollisionAvoidance: neighbours_radius={neighbours_radius} must exceed the margin "
                             f"{margin}: a pair must have its row before it reaches the margin.")
        self.n_agents = n_agents
        self.margin = float(margin)
        self.position_slice = position_slice
        self.neighbours_k, self.neighbours_radius, self.unordered = neighbours_k, neighbours_radius, unordered
        self.neighbours = neighbours_k is not None or neighbours_radius is not None

    @property
    def num_pairs(self) -> int:
        """Candidate pairs: N(N-1) ordered, N(N-1)/2 unordered."""
        n = self.n_agents * (self.n_agents - 1)
        return n // 2 if self.unordered else n

    @property
    def num_constraints(self) -> int:
        """K_max: the rows per env."""
        if self.neighbours_k is None:
            return self.num_pairs
        return min(self.n_agents * self.neighbours_k, self.num_pairs)

    def positions(self, observation: Tensor) -> Tensor:
        return observation[..., self.position_slice]

    def rows(self, observation: Tensor) -> PairRows:
        """The pairs of each env's rows (:class:`PairRows`)."""
        n, device = self.n_agents, observation.device
        dense = _dense_rows(n, self.unordered, device)
        if not self.neighbours:
            return dense
        i, j, index = dense.i, dense.j, dense.index
        positions = self.positions(observation)
        distance = torch.cdist(positions, positions)  # [*B, N, N]
        keep = torch.ones_like(distance, dtype=torch.bool)
        if self.neighbours_k is not None:
            own = torch.eye(n, dtype=torch.bool, device=device)
            nearest = distance.masked_fill(own, torch.inf).topk(self.neighbours_k, dim=-1, largest=False).indices
            if self.neighbours_radius is None and not self.unordered:
                return self._k_nearest_rows(nearest)
            keep = torch.zeros_like(keep).scatter_(-1, nearest, True)
            if self.unordered:  # a pair is in when either agent has the other among its k nearest
                keep = keep | keep.transpose(-1, -2)
        if self.neighbours_radius is not None:
            keep = keep & (distance < self.neighbours_radius)
        candidate = keep[..., i, j]  # [*B, P]
        # The first K_max kept candidates of each env, in candidate order (a stable sort of "not kept").
        order = torch.sort((~candidate).to(torch.uint8), dim=-1, stable=True).indices[..., : self.num_constraints]
        active = candidate.gather(-1, order)
        return PairRows(i[order], j[order], active, index[order], False)

    def _k_nearest_rows(self, nearest: Tensor) -> PairRows:
        """Each agent's k nearest (``nearest`` [*B, N, k], their indices), ordered: built directly
        (N k rows, all active) in the order the candidate selection of :meth:`rows` gives them (by
        i, then j), without sorting all N(N-1) candidates."""
        n = self.n_agents
        j = nearest.sort(-1).values
        i = torch.arange(n, device=nearest.device)[:, None].expand_as(j)
        i, j = i.flatten(-2), j.flatten(-2)
        index = i * (n - 1) + j - (j > i).long()
        return PairRows(i, j, torch.ones_like(i, dtype=torch.bool), index, False)

    def signal(self, observation: Tensor, rows: PairRows | None = None) -> Tensor:
        """c(x) = -distance, [*B, K] (of ``rows``' pairs; default: :meth:`rows`)."""
        rows = self.rows(observation) if rows is None else rows
        positions = self.positions(observation)
        if rows.dense:
            return -torch.linalg.vector_norm(positions[..., rows.i, :] - positions[..., rows.j, :], dim=-1)
        pick = lambda idx: positions.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, positions.shape[-1]))  # noqa: E731
        return -torch.linalg.vector_norm(pick(rows.i) - pick(rows.j), dim=-1)

    @property
    def bound(self) -> float:
        """C = -margin (the same for every constraint)."""
        return -self.margin
