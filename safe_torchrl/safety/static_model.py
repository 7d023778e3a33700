"""A shared model for the rows between one agent and a static boundary (obstacles, the arena).

One network serves every (agent, segment) row of a kind, as the pairwise model serves every
pair (:mod:`safe_torchrl.safety.pairwise`): the signal c = -clearance moves with the agent
only, so

    c(x') ~ c(x) + h(x_is) + g(x_is)^T a_i,

with x_is what the agent sees of the boundary, in the row's own frame (e1 the unit normal
from the nearest boundary point to the centre, e2 perpendicular): the clearance, capped at
``distance_cap`` (beyond contact the dynamics do not depend on it), and the agent's velocity
components. The network's outputs (g along e1 and e2, drift) are rotated back. Features are
standardized and outputs scaled by the fit data's statistics (buffers).
"""
from __future__ import annotations

import torch
from typing import NamedTuple

from torch import Tensor, nn

from safe_torchrl.obstacles import StaticConstraint, StaticRows
from safe_torchrl.safety.model import linearize

NUM_FEATURES = 3  # clearance, v (e1, e2)


class StaticFrames(NamedTuple):
    """The rows' frames and features of a batch, [B, K, ...]: what the network reads, fixed by the
    data (a fit computes them once, not every epoch)."""

    e1: Tensor
    e2: Tensor
    features: Tensor
    agent: Tensor  # [B, K]: each row's agent

    def take(self, index) -> "StaticFrames":
        pick = (lambda x: x.index_select(0, index)) if torch.is_tensor(index) else (lambda x: x[index])  # noqa: E731
        return StaticFrames(*(pick(x) for x in self))


class StaticConstraintModel(nn.Module):
    """One MLP for every (agent, segment) row: (state [B, N, 4], rows) -> (g [B, K, N * 2], drift [B, K])."""

    kind = "static"
    agent_action_dim = 2

    def __init__(self, *, hidden: int = 64, drift: bool = True, distance_cap: float = 0.5):
        super().__init__()
        if hidden < 1 or not distance_cap > 0:
            raise ValueError(f"StaticConstraintModel: hidden={hidden} must be >= 1 and distance_cap={distance_cap} > 0.")
        self.hidden, self.drift, self.distance_cap = hidden, drift, float(distance_cap)
        self.net = nn.Sequential(nn.Linear(NUM_FEATURES, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, self.agent_action_dim + 1))
        self.register_buffer("feature_mean", torch.zeros(NUM_FEATURES))
        self.register_buffer("feature_std", torch.ones(NUM_FEATURES))
        self.register_buffer("output_scale", torch.ones(()))

    def _features(self, constraint: StaticConstraint, state: Tensor, segments, rows: StaticRows):
        clearance, e1 = constraint.geometry(state, segments, rows)
        e2 = torch.stack([-e1[..., 1], e1[..., 0]], -1)
        vel = state[..., 2:4].gather(1, rows.agent.expand(state.shape[0], -1).unsqueeze(-1).expand(-1, -1, 2))
        features = torch.stack([clearance.clamp(max=self.distance_cap), (vel * e1).sum(-1), (vel * e2).sum(-1)], -1)
        return e1, e2, features

    def frames(self, constraint: StaticConstraint, state: Tensor, segments, rows: StaticRows) -> StaticFrames:
        e1, e2, features = self._features(constraint, state, segments, rows)
        return StaticFrames(e1, e2, features, rows.agent.expand(state.shape[0], -1))

    def frame_terms(self, frames: StaticFrames):
        """(g_i [B, K, 2] in world axes, drift [B, K]) of precomputed ``frames``."""
        out = self.net((frames.features - self.feature_mean) / self.feature_std) * self.output_scale
        g = out[..., :1] * frames.e1 + out[..., 1:2] * frames.e2
        drift = out[..., 2] if self.drift else torch.zeros_like(out[..., 2])
        return g, drift

    def row_terms(self, constraint: StaticConstraint, state: Tensor, segments, rows: StaticRows):
        """(g_i [B, K, 2] in world axes, drift [B, K]) of ``rows``."""
        return self.frame_terms(self.frames(constraint, state, segments, rows))

    def sensitivities(self, constraint: StaticConstraint, state: Tensor, segments, rows: StaticRows):
        """(g [B, K, N * 2], drift [B, K]): each row acts on its agent's action only."""
        g_i, drift = self.row_terms(constraint, state, segments, rows)
        batch, n, k = state.shape[0], state.shape[1], g_i.shape[1]
        g = g_i.new_zeros(batch, k, n, self.agent_action_dim)
        index = rows.agent.expand(batch, -1)[..., None, None].expand(batch, k, 1, self.agent_action_dim)
        g.scatter_(2, index, g_i.unsqueeze(2))
        return g.flatten(2), drift

    def predict(self, frames: StaticFrames, signal: Tensor, action: Tensor) -> Tensor:
        """The predicted next signal [B, K] of rows with ``frames`` (:meth:`frames`) for the joint
        action [B, N * 2]."""
        g_i, drift = self.frame_terms(frames)
        a = action.reshape(action.shape[0], -1, self.agent_action_dim)
        a_i = a.gather(1, frames.agent.unsqueeze(-1).expand(-1, -1, self.agent_action_dim))
        return signal + drift + (g_i * a_i).sum(-1)

    def linearized_constraints(self, constraint: StaticConstraint, state: Tensor, segments, decay: float = 1.0,
                               disturbance: float = 0.0, error_margin: float = 0.0) -> tuple[Tensor, Tensor]:
        """(G [B, K, N * 2], h [B, K]) of the constraint's rows at ``state``."""
        rows = constraint.rows(state, segments)
        signal = constraint.signal(state, segments, rows)
        return linearize(*self.sensitivities(constraint, state, segments, rows), signal, constraint.bound, decay,
                         disturbance, error_margin)

    @torch.no_grad()
    def set_normalization(self, frames: StaticFrames, signal: Tensor, next_signal: Tensor) -> None:
        """Standardize the features and scale the outputs by the fit data's statistics (its rows'
        ``frames`` and signals [M, K])."""
        features = frames.features.reshape(-1, NUM_FEATURES)
        self.feature_mean.copy_(features.mean(0))
        self.feature_std.copy_(features.std(0).clamp(min=1e-6))
        self.output_scale.copy_((next_signal - signal).std().clamp(min=1e-6))

    def config(self) -> dict:
        return {"kind": self.kind, "hidden": self.hidden, "drift": self.drift, "distance_cap": self.distance_cap}
