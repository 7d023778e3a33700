"""Constraints between each agent and the static world: obstacles (``agent_obstacle``) and the arena (``arena``).

Both keep an agent's centre at least ``margin`` from a static boundary made of line
segments: the static entities' segments (:class:`~safe_torchrl.envs.world.WorldState`'s
``("world", "segments")``; a sphere is a point segment whose thickness is its radius) or
the arena's four walls (VMAS's ``x_semidim``/``y_semidim``). The signal of a row (agent i,
segment s) is c = -clearance, the centre's distance to the segment minus the segment's
thickness, and the bound C = -margin, the same form as the agent-agent rows
(:class:`~safe_torchrl.constraints.CollisionAvoidance`).

``agent_obstacle`` keeps, for each agent, the rows of its ``k`` nearest segments (K = N k,
the nearest first); ``arena`` has every wall for every agent (K = 4N, fewer for a bound on
one axis only).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from safe_torchrl import keys

KINDS = ("agent_agent", "agent_obstacle", "arena")
STATIC_KINDS = ("agent_obstacle", "arena")


def arena_segments(arena: tuple[float, float]) -> Tensor:
    """The arena's walls as segments [W, 4] (W = 4, or 2 with a bound on one axis only)."""
    x, y = arena
    walls = []
    if math.isfinite(y):
        span = x if math.isfinite(x) else 1e6
        walls += [(-span, -y, span, -y), (-span, y, span, y)]
    if math.isfinite(x):
        span = y if math.isfinite(y) else 1e6
        walls += [(-x, -span, -x, span), (x, -span, x, span)]
    return torch.tensor(walls, dtype=torch.float32)


def nearest_points(positions: Tensor, segments: Tensor) -> tuple[Tensor, Tensor]:
    """(distance [*B, N, M], nearest point [*B, N, M, 2]) of each centre [*B, N, 2] to each segment [*B, M, 4]."""
    a, b = segments[..., None, :, :2], segments[..., None, :, 2:]  # [*B, 1, M, 2]
    p = positions[..., :, None, :]  # [*B, N, 1, 2]
    ab = b - a
    length2 = (ab * ab).sum(-1)
    t = (((p - a) * ab).sum(-1) / length2.clamp(min=1e-12)).clamp(0.0, 1.0)
    point = a + t.unsqueeze(-1) * ab
    return torch.linalg.vector_norm(p - point, dim=-1), point


class StaticRows(NamedTuple):
    """The rows of a batch: row k of an env is (agent[k], segment[k]); ``agent`` is [K], ``segment`` [B, K]."""

    agent: Tensor
    segment: Tensor


class StaticConstraint:
    """Rows keeping each agent's centre ``margin`` from static segments (see the module docstring).

    Args:
        kind: ``"agent_obstacle"`` (segments from the step's ``segments_key``) or ``"arena"``.
        n_agents: the team size.
        margin: the least centre-to-boundary distance (>= the agents' radii).
        thickness: per segment, its distance to the entity's boundary ([M]; default 0).
        arena: the arena's half widths (``arena`` kind).
        k: ``agent_obstacle``: rows per agent, its k nearest segments (None: all of them).
    """

    def __init__(self, kind: str, n_agents: int, margin: float, *, thickness: Tensor | None = None,
                 arena: tuple[float, float] | None = None, k: int | None = None, num_segments: int | None = None):
        if kind not in STATIC_KINDS:
            raise ValueError(f"StaticConstraint: kind={kind!r}; choose one of {STATIC_KINDS}.")
        if kind == "arena" and arena is None:
            raise ValueError("StaticConstraint: kind='arena' needs the arena's half widths (arena=(x, y)).")
        self.kind, self.n_agents, self.margin = kind, n_agents, float(margin)
        self.walls = arena_segments(arena) if kind == "arena" else None
        m = self.walls.shape[0] if self.walls is not None else num_segments
        if m is None or m < 1:
            raise ValueError(f"StaticConstraint: kind={kind!r} has no segments (num_segments={m}).")
        self.num_segments = m
        self.thickness = (torch.zeros(m) if thickness is None or kind == "arena"
                          else torch.as_tensor(thickness, dtype=torch.float32))
        self.k = m if (k is None or kind == "arena") else min(int(k), m)
        self.segments_key = keys.SEGMENTS

    @property
    def num_constraints(self) -> int:
        return self.n_agents * self.k

    @property
    def bound(self) -> float:
        return -self.margin

    def segments(self, state: Tensor, segments: Tensor | None) -> Tensor:
        """The segments [B, M, 4] the rows refer to (the arena's walls, or the step's)."""
        if self.walls is not None:
            return self.walls.to(state.device).expand(state.shape[0], -1, -1)
        if segments is None:
            raise ValueError(f"StaticConstraint({self.kind!r}): the data hold no {self.segments_key} (add "
                             f"safe_torchrl.envs.world.WorldState to the env).")
        return segments

    def clearances(self, state: Tensor, segments: Tensor | None) -> tuple[Tensor, Tensor]:
        """(clearance [B, N, M], nearest point [B, N, M, 2]) of every agent to every segment."""
        distance, point = nearest_points(state[..., :2], self.segments(state, segments))
        return distance - self.thickness.to(distance.device), point

    def rows(self, state: Tensor, segments: Tensor | None) -> StaticRows:
        """Each agent's ``k`` nearest segments (``arena``: every wall)."""
        batch, n = state.shape[0], self.n_agents
        agent = torch.arange(n, device=state.device).repeat_interleave(self.k)
        if self.k == self.num_segments:
            segment = torch.arange(self.k, device=state.device).repeat(n).expand(batch, -1)
        else:
            clearance = self.clearances(state, segments)[0]
            segment = clearance.topk(self.k, dim=-1, largest=False).indices.reshape(batch, -1)
        return StaticRows(agent, segment)

    def geometry(self, state: Tensor, segments: Tensor | None, rows: StaticRows) -> tuple[Tensor, Tensor]:
        """(clearance [B, K], unit normal from the boundary to the centre [B, K, 2]) of ``rows``."""
        clearance, point = self.clearances(state, segments)
        batch = state.shape[0]
        agent = rows.agent.expand(batch, -1)
        c = clearance[torch.arange(batch, device=state.device)[:, None], agent, rows.segment]
        nearest = point[torch.arange(batch, device=state.device)[:, None], agent, rows.segment]
        r = state[..., :2].gather(1, agent.unsqueeze(-1).expand(-1, -1, 2)) - nearest
        d = torch.linalg.vector_norm(r, dim=-1, keepdim=True)
        unit_x = torch.zeros_like(r)
        unit_x[..., 0] = 1.0
        return c, torch.where(d > 1e-9, r / d.clamp(min=1e-9), unit_x)

    def signal(self, state: Tensor, segments: Tensor | None, rows: StaticRows | None = None) -> Tensor:
        """c(x) = -clearance [B, K] of ``rows`` (default: :meth:`rows`)."""
        rows = self.rows(state, segments) if rows is None else rows
        return -self.geometry(state, segments, rows)[0]

    def contacts(self, state: Tensor, segments: Tensor | None, radii: Tensor,
                 segment_entity: Tensor | None = None) -> Tensor:
        """Per (agent, entity) (``arena``: per (agent, wall)): the agent's body overlaps it. [*B, N * E] bool."""
        flat = state.reshape(-1, *state.shape[-2:])
        segs = None if segments is None else segments.reshape(-1, *segments.shape[-2:])
        clearance = self.clearances(flat, segs)[0]  # [B, N, M]
        touching = clearance < radii.to(clearance.device)[:, None]
        if segment_entity is not None and self.walls is None:
            entities = int(segment_entity.max()) + 1
            index = segment_entity.to(touching.device).expand_as(touching)
            touching = torch.zeros(*touching.shape[:-1], entities, dtype=torch.uint8, device=touching.device
                                   ).scatter_reduce(-1, index, touching.to(torch.uint8), "amax").bool()
        return touching.reshape(*state.shape[:-2], -1)
