"""A shared pairwise constraint model: one network for every pair, so one fit serves every team size.

The per-pair model (:class:`~safe_torchrl.safety.model.ConstraintModel`, the paper's) has one
network per ordered pair, reading the whole joint state: N(N-1) networks, fitted for one N.
Here one network maps what both agents of a pair can see to the sensitivities of their
distance d_ij to their own actions and the drift:

    c_ij(x') ~ c_ij(x) + h(x_ij) + g_i(x_ij)^T a_i + g_j(x_ij)^T a_j,   c_ij = -d_ij,

with x_ij = (relative position, both velocities). Symmetries of the dynamics are built in,
so the network does not have to learn them from data:

- **permutation:** the same network for every pair, and (i, j) and (j, i) get the same row
  (the outputs are averaged over both orders);
- **translation and rotation:** the features are expressed in the pair's own frame
  (e1 along p_i - p_j, e2 perpendicular): the distance and the velocities' components;
  the predicted sensitivities are rotated back;
- **far pairs:** the distance feature is capped at ``distance_cap``. Beyond contact range a
  pair's dynamics do not depend on its distance, so a model fitted in a small arena is
  not asked to extrapolate in a larger one.

Features are standardized and outputs scaled by statistics of the fit data
(:meth:`set_normalization`), kept as buffers.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from safe_torchrl.constraints import POSITION, VELOCITY, PairRows, ordered_pairs
from safe_torchrl.safety.model import linearize

NUM_FEATURES = 5  # distance, v_i (e1, e2), v_j (e1, e2)


class PairwiseConstraintModel(nn.Module):
    """One MLP for all pairs: per-agent observations [B, N, d] -> (g [B, K, N * 2], drift [B, K]).

    Args:
        hidden: width of the two hidden layers.
        drift: predict the action-independent term drift(x) too.
        distance_cap: distances above this read as this (signal units).
        position_slice, velocity_slice: where position and velocity sit in an agent's observation.
    """

    kind = "pairwise"
    agent_action_dim = 2  # the frame rotation needs actions in the position plane

    def __init__(self, *, hidden: int = 64, drift: bool = True, distance_cap: float = 1.0,
                 position_slice: slice = POSITION, velocity_slice: slice = VELOCITY):
        super().__init__()
        if hidden < 1 or not distance_cap > 0:
            raise ValueError(f"PairwiseConstraintModel: hidden={hidden} must be >= 1 and distance_cap="
                             f"{distance_cap} > 0.")
        self.hidden, self.drift, self.distance_cap = hidden, drift, float(distance_cap)
        self.position_slice, self.velocity_slice = position_slice, velocity_slice
        self.net = nn.Sequential(nn.Linear(NUM_FEATURES, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 2 * self.agent_action_dim + 1))
        self.register_buffer("feature_mean", torch.zeros(NUM_FEATURES))
        self.register_buffer("feature_std", torch.ones(NUM_FEATURES))
        self.register_buffer("output_scale", torch.ones(()))

    # ------------------------------------------------------------------ the pair network

    def _frame(self, observation: Tensor, i: Tensor, j: Tensor):
        """Per row: the frame (e1, e2) [B, K, 2] each and the features [B, K, 5] of (i, j)."""
        pos, vel = observation[..., self.position_slice], observation[..., self.velocity_slice]
        i, j = i.expand(observation.shape[0], -1), j.expand(observation.shape[0], -1)
        pick = lambda x, idx: x.gather(1, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1]))  # noqa: E731
        r = pick(pos, i) - pick(pos, j)
        d = torch.linalg.vector_norm(r, dim=-1, keepdim=True)
        unit_x = torch.zeros_like(r)
        unit_x[..., 0] = 1.0
        e1 = torch.where(d > 1e-9, r / d.clamp(min=1e-9), unit_x)  # coincident agents: any frame
        e2 = torch.stack([-e1[..., 1], e1[..., 0]], -1)
        vi, vj = pick(vel, i), pick(vel, j)
        features = torch.cat([d.clamp(max=self.distance_cap), (vi * e1).sum(-1, keepdim=True),
                              (vi * e2).sum(-1, keepdim=True), (vj * e1).sum(-1, keepdim=True),
                              (vj * e2).sum(-1, keepdim=True)], -1)
        return e1, e2, features

    def _outputs(self, features: Tensor) -> Tensor:
        out = self.net((features - self.feature_mean) / self.feature_std) * self.output_scale
        return out if self.drift else torch.cat([out[..., :-1], torch.zeros_like(out[..., -1:])], -1)

    def pair_terms(self, observation: Tensor, i: Tensor, j: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(g_i, g_j [B, K, 2], drift [B, K]) of rows (i, j), symmetric in the pair's order."""
        e1, e2, features = self._frame(observation, i, j)
        # The swapped order sees -e1, -e2: its features are the distance and the negated,
        # exchanged velocity components.
        swapped = torch.cat([features[..., :1], -features[..., 3:5], -features[..., 1:3]], -1)
        out, out_swapped = self._outputs(features), self._outputs(swapped)
        world = lambda c: c[..., :1] * e1 + c[..., 1:2] * e2  # noqa: E731 - frame -> world
        g_i = 0.5 * (world(out[..., 0:2]) - world(out_swapped[..., 2:4]))
        g_j = 0.5 * (world(out[..., 2:4]) - world(out_swapped[..., 0:2]))
        return g_i, g_j, 0.5 * (out[..., 4] + out_swapped[..., 4])

    # ------------------------------------------------------------------ the layer's interface

    def _rows(self, observation: Tensor, rows: PairRows | None) -> tuple[Tensor, Tensor]:
        if rows is not None:
            return rows.i, rows.j
        i, j = ordered_pairs(observation.shape[-2])
        return i.to(observation.device), j.to(observation.device)

    def sensitivities(self, observation: Tensor, rows: PairRows | None = None) -> tuple[Tensor, Tensor]:
        """(g [B, K, N * 2], drift [B, K]) for ``rows`` (default: every ordered pair)."""
        i, j = self._rows(observation, rows)
        g_i, g_j, drift = self.pair_terms(observation, i, j)
        batch, n = observation.shape[0], observation.shape[1]
        k = g_i.shape[1]
        g = g_i.new_zeros(batch, k, n, self.agent_action_dim)
        index = lambda idx: idx.expand(batch, -1)[..., None, None].expand(batch, k, 1, self.agent_action_dim)  # noqa: E731
        g.scatter_add_(2, index(i), g_i.unsqueeze(2))
        g.scatter_add_(2, index(j), g_j.unsqueeze(2))
        return g.flatten(2), drift

    def predict(self, observation: Tensor, signal: Tensor, action: Tensor, rows: PairRows | None = None) -> Tensor:
        """The predicted next signal [B, K] for per-agent observations [B, N, d] and the joint
        action [B, N * 2], without building the dense rows."""
        i, j = self._rows(observation, rows)
        g_i, g_j, drift = self.pair_terms(observation, i, j)
        a = action.reshape(action.shape[0], -1, self.agent_action_dim)
        pick = lambda idx: a.gather(1, idx.expand(a.shape[0], -1).unsqueeze(-1).expand(-1, -1, a.shape[-1]))  # noqa: E731
        return signal + drift + (g_i * pick(i)).sum(-1) + (g_j * pick(j)).sum(-1)

    def linearized_constraints(self, observation: Tensor, signal: Tensor, bound, decay: float = 1.0,
                               disturbance: float = 0.0, error_margin: float = 0.0,
                               rows: PairRows | None = None) -> tuple[Tensor, Tensor]:
        """(G, h) as :meth:`ConstraintModel.linearized_constraints`, from per-agent observations."""
        return linearize(*self.sensitivities(observation, rows), signal, bound, decay, disturbance, error_margin)

    @torch.no_grad()
    def set_normalization(self, observation: Tensor, signal: Tensor, next_signal: Tensor) -> None:
        """Standardize the features and scale the outputs by the fit data's statistics
        (observations [M, N, d], signals of every ordered pair [M, K])."""
        i, j = self._rows(observation, None)
        features = self._frame(observation, i, j)[2].reshape(-1, NUM_FEATURES)
        self.feature_mean.copy_(features.mean(0))
        self.feature_std.copy_(features.std(0).clamp(min=1e-6))
        self.output_scale.copy_((next_signal - signal).std().clamp(min=1e-6))

    def config(self) -> dict:
        return {"kind": self.kind, "hidden": self.hidden, "drift": self.drift, "distance_cap": self.distance_cap}
