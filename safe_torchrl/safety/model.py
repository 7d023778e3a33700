"""The learned constraint model: c_j(x') ~ c_j(x) [+ h_j(x)] + g_j(x)^T a.

One sensitivity network g_j per constraint (the paper's Eq. (1), ``kind=per_pair``), each a
state -> hidden (ReLU) -> action MLP, stored as one batched ensemble so all K
networks run in a single pair of batched matmuls. With ``drift=True`` each
network has one more output, an action-independent term h_j(x): in VMAS the
velocity moves agents more per step than the action does, which a pure
g^T a model cannot explain. (The shared pair network, ``kind=pairwise``, is in
:mod:`safe_torchrl.safety.pairwise`.)

:func:`linearize` turns any model's (g, drift(x)) (sensitivities, drift) into the projection's rows ``G a <= h``.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def linearize(g: Tensor, drift: Tensor, signal: Tensor, bound, decay: float = 1.0, disturbance: float = 0.0,
              error_margin: float = 0.0) -> tuple[Tensor, Tensor]:
    """(G, h) of ``G a <= h`` from sensitivities ``g`` [B, K, A] and drift [B, K] (see
    :meth:`ConstraintModel.linearized_constraints`)."""
    gap = bound - signal
    h = decay * gap - drift  # decay 1: (bound - signal) - drift, bit for bit
    if disturbance > 0:
        h = h - disturbance * g.abs().sum(-1)
    if error_margin > 0:
        h = h - gap.clamp(0.0, error_margin)
    return g, h


class ConstraintModel(nn.Module):
    """K independent networks x [B, S] -> (g [B, K, A], drift [B, K]).

    The networks share no parameters; each is trained on its own constraint's
    loss (Eq. (2)), which a sum over constraints does exactly with Adam.
    """

    kind = "per_pair"

    def __init__(self, state_dim: int, action_dim: int, num_constraints: int, *, hidden: int = 10,
                 drift: bool = False):
        super().__init__()
        for name, value in (("state_dim", state_dim), ("action_dim", action_dim),
                            ("num_constraints", num_constraints), ("hidden", hidden)):
            if value < 1:
                raise ValueError(f"ConstraintModel: {name}={value}; it must be >= 1.")
        self.state_dim, self.action_dim, self.num_constraints = state_dim, action_dim, num_constraints
        self.hidden, self.drift = hidden, drift
        out = action_dim + int(drift)
        self.w1 = nn.Parameter(torch.empty(num_constraints, state_dim, hidden))
        self.b1 = nn.Parameter(torch.empty(num_constraints, hidden))
        self.w2 = nn.Parameter(torch.empty(num_constraints, hidden, out))
        self.b2 = nn.Parameter(torch.empty(num_constraints, out))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """nn.Linear's default initialization, per network."""
        for w, b in ((self.w1, self.b1), (self.w2, self.b2)):
            bound = 1.0 / math.sqrt(w.shape[1])
            nn.init.uniform_(w, -bound, bound)
            nn.init.uniform_(b, -bound, bound)

    def forward(self, state: Tensor) -> tuple[Tensor, Tensor]:
        # Every network reads the same state: the first layers are one [S, K*H] matrix product; the
        # second ones a batch of K products. (Bit for bit the two einsums' values and gradients,
        # in fewer and larger kernels: ~1.5x faster forward+backward at batch 1024.)
        k, s, h = self.w1.shape
        hidden = torch.relu(torch.addmm(self.b1.reshape(-1), state.reshape(-1, s),
                                        self.w1.permute(1, 0, 2).reshape(s, k * h)))
        out = torch.baddbmm(self.b2.unsqueeze(1), hidden.view(-1, k, h).transpose(0, 1), self.w2).transpose(0, 1)
        out = out.reshape(*state.shape[:-1], k, out.shape[-1])
        g = out[..., : self.action_dim]
        drift = out[..., self.action_dim] if self.drift else out.new_zeros(out.shape[:-1])
        return g, drift

    def sensitivities(self, observation: Tensor, rows=None) -> tuple[Tensor, Tensor]:
        """(g [B, K, A], drift [B, K]) from per-agent observations [B, N, d] (or the joint state
        [B, S]); with ``rows`` (:class:`~safe_torchrl.constraints.PairRows`), those rows' networks."""
        g, drift = self(observation.flatten(-2) if observation.ndim == 3 else observation)
        if rows is not None and not (rows.dense and rows.index.shape[-1] == self.num_constraints):
            index = rows.index.expand(g.shape[0], -1)
            g = g.gather(1, index.unsqueeze(-1).expand(*index.shape, g.shape[-1]))
            drift = drift.gather(1, index)
        return g, drift

    def predict(self, state: Tensor, signal: Tensor, action: Tensor, rows=None) -> Tensor:
        """The predicted next signal c(x') ~ c(x) + drift(x) + g(x)^T a, [B, K] (``state``: the joint
        state [B, S] or per-agent observations [B, N, d]; ``action`` joint [B, A])."""
        g, drift = self.sensitivities(state, rows)
        return signal + drift + torch.einsum("bkn,bn->bk", g, action)

    def linearized_constraints(self, state: Tensor, signal: Tensor, bound, decay: float = 1.0,
                               disturbance: float = 0.0, error_margin: float = 0.0) -> tuple[Tensor, Tensor]:
        """(G, h) of the projection's ``G a <= h``: the predicted next signal may close at most the
        share ``decay`` of the current gap to the bound, whatever a disturbance of size
        ``disturbance`` does, with up to ``error_margin`` to spare for the model's own error,

            c(x) + drift(x) + g(x)^T (a + w) + r(x) <= C + (1 - decay) (c(x) - C)  for every |w|_inf <= disturbance,
            i.e.  G = g,  h = decay (C - c) - drift(x) - disturbance * ||g||_1 - r(x),
            with the reserve r(x) = clamp(C - c, 0, error_margin).

        ``decay = 1`` is the paper's one-step condition c(x') <= C. ``decay`` in (0, 1) is a
        discrete-time control-barrier condition: far from the bound it slows the approach
        early; past the bound (c > C) it asks for a recovery of ``decay`` times the excess
        instead of all of it in one step. ``disturbance > 0`` gives robust rows for a
        disturbance added to the executed action (in action units, per dimension, as the
        ED case study's): each row is tightened by its worst case, max_w g^T w.
        ``error_margin`` (signal units) covers a prediction error up to that size: the rows
        keep it in reserve once the gap exceeds it, and phase it in over the gap, so a
        state at or past the bound gets the same rows as without it (a reserve there
        would only ask for a recovery the agents cannot make, and the hard QP would fail).
        """
        return linearize(*self(state), signal, bound, decay, disturbance, error_margin)

    def config(self) -> dict:
        return {"kind": self.kind, "state_dim": self.state_dim, "action_dim": self.action_dim,
                "num_constraints": self.num_constraints, "hidden": self.hidden, "drift": self.drift}
