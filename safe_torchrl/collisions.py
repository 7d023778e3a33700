"""Which bodies are in contact, per constraint kind, read from the world's state.

- ``agent_agent``: per unordered pair (i < j, row-major), centres closer than r_i + r_j
  (the paper's collision; summed over steps, pair-steps in collision);
- ``agent_obstacle``: per (agent, static entity), the agent's body overlaps the entity
  (its centre within r_i of the entity's boundary segments, a sphere's radius added);
- ``arena``: per (agent, wall), the body reaches past the arena's bound.

:class:`ContactCounter` gives these per step; :class:`~safe_torchrl.metrics.EpisodeTracker`
sums them per episode with the inherited/new split.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor

from safe_torchrl import keys
from safe_torchrl.constraints import colliding_pairs
from safe_torchrl.obstacles import StaticConstraint


def kinds_of(geometry) -> tuple[str, ...]:
    """The kinds a world has bodies for (:class:`~safe_torchrl.envs.world.WorldGeometry`)."""
    kinds = ["agent_agent"] if geometry.n_agents >= 2 else []
    if geometry.num_segments:
        kinds.append("agent_obstacle")
    if geometry.arena is not None:
        kinds.append("arena")
    return tuple(kinds)


def agent_contacts(positions: Tensor, radii: Sequence[float]) -> Tensor:
    """Per unordered pair (i < j): centres closer than r_i + r_j, [*B, N, 2] -> [*B, N(N-1)/2]."""
    if len(set(radii)) == 1:
        return colliding_pairs(positions, radii[0])
    n = positions.shape[-2]
    i, j = torch.triu_indices(n, n, offset=1, device=positions.device)
    r = torch.as_tensor(radii, dtype=positions.dtype, device=positions.device)
    distance = torch.linalg.vector_norm(positions[..., i, :] - positions[..., j, :], dim=-1)
    return distance < r[i] + r[j]


class ContactCounter:
    """Contacts per kind at a step's state (or its ``next`` state).

    Args:
        radii: each agent's radius.
        kinds: the kinds counted (default: agent_agent only).
        geometry: the world's :class:`~safe_torchrl.envs.world.WorldGeometry` (segments and arena),
            needed for ``agent_obstacle`` and ``arena``.
        positions: maps a step's TensorDict to positions [*B, N, 2]; default: ``("agents", "state")``.
    """

    def __init__(self, radii: Sequence[float], kinds: Sequence[str] = ("agent_agent",), *, geometry=None,
                 positions: Callable[[TensorDictBase], Tensor] | None = None):
        self.radii, self.kinds = tuple(float(r) for r in radii), tuple(kinds)
        self.positions = positions or (lambda td: td.get(keys.AGENT_STATE)[..., :2])
        self.static = {}
        if geometry is not None:
            self.segment_entity = torch.tensor(geometry.segment_entity, dtype=torch.long)
            for kind in self.kinds:
                if kind == "agent_obstacle":
                    self.static[kind] = StaticConstraint(kind, len(self.radii), 0.0, num_segments=geometry.num_segments,
                                                         thickness=torch.tensor(geometry.segment_thickness))
                elif kind == "arena":
                    self.static[kind] = StaticConstraint(kind, len(self.radii), 0.0, arena=geometry.arena)
        missing = [k for k in self.kinds if k != "agent_agent" and k not in self.static]
        if missing:
            raise ValueError(f"ContactCounter: kinds {missing} need the world's geometry (geometry=...).")

    @classmethod
    def of_world(cls, geometry) -> "ContactCounter":
        """Every kind the world has bodies for."""
        return cls(geometry.radii, kinds_of(geometry), geometry=geometry)

    def __call__(self, td: TensorDictBase) -> dict[str, Tensor]:
        """{kind: bool [*B, P_kind]} at ``td``'s state."""
        out = {}
        for kind in self.kinds:
            if kind == "agent_agent":
                out[kind] = agent_contacts(self.positions(td), self.radii)
                continue
            state = td.get(keys.AGENT_STATE)
            segments = td.get(keys.SEGMENTS, None)
            static = self.static[kind]
            radii = torch.tensor(self.radii, dtype=state.dtype)
            out[kind] = static.contacts(state, segments, radii,
                                        self.segment_entity if kind == "agent_obstacle" else None)
        return out
