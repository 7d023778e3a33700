"""Independent blocks: a projection whose rows couple few coordinates is many small projections.

The objective ``1/2 ||a - a0||^2 (+ rho sum eps)`` and the box are separable over coordinates,
so coordinates that no chain of rows couples are independent problems. A large team's pair rows
(4 nonzeros each) couple an agent only with its close neighbours, and most of its rows cannot
bind at all: solving the whole team as one dense QP makes each interior-point iteration a
2N x 2N factor, which grows as N^3 while the work that matters grows as N. So, per instance (CPU):

1. A row that no point of the box can violate (``max over the box of g^T a < h``) never binds:
   its multiplier and slack are 0 at the optimum, and it is dropped.
2. The coordinates of the remaining rows fall into connected components (two coordinates are
   joined by a row that weighs both); each component, with its coordinates and rows, is a
   projection of its own. A coordinate in none keeps its clipped action.
3. A component whose clipped action meets its rows strictly is its own projection (the clip),
   as an instance is in :func:`safe_torchrl.safety.projection._solve_unsafe_only`.

The components left are solved in batches by size class (up to 8 coordinates, 16, 32, ...),
each padded to its widest (padding coordinates: 0 in [-1, 1] with no row; padding rows:
``0 <= 1``), and the answers are put back in place. Gathering
and putting back are indexing ops on the caller's tensors, so the gradient is each block's. An
instance's status is its worst block's; a hard instance that a block leaves infeasible or
unsolved gets the whole fallback (its clipped action), as it would unsplit.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from safe_torchrl.safety.solvers.result import Projection, Status, clip_to_box

# How bad each status is (the index is the status): an instance reports its worst block's.
_SEVERITY = torch.tensor([0, 4, 2, 1, 3])  # SOLVED, INFEASIBLE, NOT_FINITE, APPROXIMATE, UNSOLVED
_BY_SEVERITY = torch.tensor([int(Status.SOLVED), int(Status.APPROXIMATE), int(Status.NOT_FINITE),
                             int(Status.UNSOLVED), int(Status.INFEASIBLE)])


@dataclass(frozen=True)
class Blocks:
    """Where each block comes from: block c is instance ``instance[c]``'s coordinates ``coords[c]``
    and rows ``rows[c]`` (padded; ``coord_valid`` and ``row_valid`` mark the real ones)."""

    instance: Tensor  # [C]
    coords: Tensor  # [C, n_b]
    coord_valid: Tensor  # [C, n_b] bool
    rows: Tensor  # [C, K_b]
    row_valid: Tensor  # [C, K_b] bool

    def gather(self, a0: Tensor, G: Tensor, h: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, ...]:
        """The blocks' ``(a0, G, h, lo, hi)`` [C, n_b], [C, K_b, n_b], ... (differentiable)."""
        b, cv, rv = self.instance, self.coord_valid, self.row_valid
        G_b = G[b[:, None, None], self.rows[:, :, None], self.coords[:, None, :]]
        G_b = G_b * (rv[:, :, None] & cv[:, None, :]).to(G.dtype)
        h_b = torch.where(rv, h[b[:, None], self.rows], 1.0)
        a0_b = torch.where(cv, a0[b[:, None], self.coords], 0.0)
        lo_b = torch.where(cv, lo[b[:, None], self.coords], -1.0)
        hi_b = torch.where(cv, hi[b[:, None], self.coords], 1.0)
        return a0_b, G_b, h_b, lo_b, hi_b

    def put_into(self, part: Projection, action: Tensor, slack: Tensor, severity: Tensor) -> tuple[Tensor, ...]:
        """``(action, slack, severity)`` with this class's answers ``part`` in place."""
        inst_c = self.instance[:, None].expand_as(self.coords)[self.coord_valid]
        action = action.index_put((inst_c, self.coords[self.coord_valid]), part.action[self.coord_valid])
        inst_r = self.instance[:, None].expand_as(self.rows)[self.row_valid]
        slack = slack.index_put((inst_r, self.rows[self.row_valid]), part.slack[self.row_valid])
        severity = severity.scatter_reduce(0, self.instance, _SEVERITY[part.status.long()], "amax")
        return action, slack, severity


def find_blocks(a0: Tensor, G: Tensor, h: Tensor, lo: Tensor, hi: Tensor, max_share: float) -> list[Blocks] | None:
    """The blocks of a batch to solve (module doc), one :class:`Blocks` per size class (each padded
    to its widest), or None where splitting does not pay: the blocks' padded size (the sum of
    ``C n_b^3``, what the factors cost) would exceed ``max_share`` of the batch's (``B n^3``), or a
    row that weighs no coordinate could still bind (that is for the whole solver).

    Works on G's nonzeros as a list (row, coordinate, weight), with rows numbered ``b K + k`` and
    coordinates ``b n + j`` over the whole batch: a few dozen ops on that list, whatever B, K, n."""
    B, K, n = G.shape
    with torch.no_grad():
        Gd = G.detach()
        b, k, j = (Gd != 0).nonzero(as_tuple=True)
        row, coord = b * K + k, b * n + j
        g = Gd[b, k, j].double()
        hd = h.detach().double().flatten()
        lo_c, hi_c = lo.detach().double().flatten()[coord], hi.detach().double().flatten()[coord]
        reach = torch.zeros_like(hd).index_add_(0, row, g.clamp(min=0) * hi_c + g.clamp(max=0) * lo_c)
        # Rounding allowance: a row is dropped only where the box cannot reach it by far more.
        scale = hd.abs().index_add_(0, row, g.abs() * torch.maximum(lo_c.abs(), hi_c.abs()))
        live = reach >= hd - 1e-10 * scale  # the rows some point of the box violates
        has = torch.zeros_like(live).index_fill_(0, row, True)  # the rows that weigh some coordinate
        if bool((live & ~has).any()):
            return None
        keep = live[row]
        row, coord, g = row[keep], coord[keep], g[keep]
        if row.numel() == 0:
            return []
        clip = clip_to_box(a0.detach().double(), lo.detach().double(), hi.detach().double()).flatten()
        violated = live & (torch.zeros_like(hd).index_add_(0, row, g * clip[coord]) >= hd)
        label = _components(row, coord, B * K, B * n)  # the smallest coordinate of each one's component
        none = B * n  # the label of a row with no live coordinate
        row_label = torch.full((B * K,), none, device=G.device).scatter_reduce_(0, row, label[coord], "amin")
        # Only the components with a row violated at the clip are solved.
        unsafe = torch.zeros(B * n + 1, dtype=torch.bool, device=G.device).index_fill_(0, row_label[violated], True)
        coord_in = torch.zeros(B * n, dtype=torch.bool, device=G.device).index_fill_(0, coord, True)
        coord_in &= unsafe[label]
        row_in = unsafe[row_label] & (row_label < none)
        keys, sizes = torch.unique(label[coord_in], return_counts=True)
        # Size classes: up to 8 coordinates (4 agents), then up to 16, 32, ...; each is one batch.
        size_class = torch.log2(sizes.double().clamp(min=8)).ceil().long()
        classes = torch.unique(size_class).tolist()
        widest = [int(sizes[size_class == c].max()) for c in classes]
        counts = [int((size_class == c).sum()) for c in classes]
        if sum(count * width ** 3 for count, width in zip(counts, widest)) > max_share * B * n ** 3:
            return None
        coord_ids = coord_in.nonzero().squeeze(1)
        coord_keys = label[coord_ids]
        row_ids = row_in.nonzero().squeeze(1)
        row_keys = row_label[row_ids]
        coord_class = size_class[torch.searchsorted(keys, coord_keys)]
        row_class = size_class[torch.searchsorted(keys, row_keys)]
        out = []
        for c, width in zip(classes, widest):
            class_keys = keys[size_class == c]
            in_rows = row_class == c
            coords, coord_valid = _members(coord_ids[coord_class == c], coord_keys[coord_class == c], class_keys,
                                           width)
            rows, row_valid = _members(row_ids[in_rows], row_keys[in_rows], class_keys,
                                       int(torch.unique(row_keys[in_rows], return_counts=True)[1].max()))
            out.append(Blocks(torch.div(class_keys, n, rounding_mode="floor"), coords % n, coord_valid, rows % K,
                              row_valid))
        return out


def _components(row: Tensor, coord: Tensor, rows: int, coords: int) -> Tensor:
    """[coords] int64: for each coordinate, the smallest coordinate joined to it by a chain of rows
    (itself where none), by min-label propagation with pointer jumping; entry e of the lists says
    that row ``row[e]`` weighs coordinate ``coord[e]``."""
    label = torch.arange(coords, device=row.device)
    for _ in range(coords):
        row_min = torch.full((rows,), coords, device=row.device).scatter_reduce_(0, row, label[coord], "amin")
        new = label.scatter_reduce(0, coord, row_min[row], "amin")
        new = new[new]  # pointer jumping: a label's own label is in the same component
        if torch.equal(new, label):
            break
        label = new
    return label


def _members(ids: Tensor, key: Tensor, keys: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """For each block ``keys[c]`` (sorted), the ``ids`` (ascending) whose ``key`` is it, padded to
    ``width``: ``(index [C, width], valid [C, width])``."""
    block = torch.searchsorted(keys, key)
    order = torch.argsort(block, stable=True)
    block, ids = block[order], ids[order]
    counts = torch.bincount(block, minlength=keys.numel())
    slot = torch.arange(block.numel(), device=ids.device) - (torch.cumsum(counts, 0) - counts)[block]
    index = torch.zeros(keys.numel(), width, dtype=torch.long, device=ids.device)
    valid = torch.zeros(keys.numel(), width, dtype=torch.bool, device=ids.device)
    index[block, slot] = ids
    valid[block, slot] = True
    return index, valid


def solve_in_blocks(solve: Callable[..., Projection], action: Tensor, G: Tensor, h: Tensor, lo: Tensor,
                    hi: Tensor, *, soft: bool, max_share: float) -> Projection | None:
    """``solve(a0, G, h, lo, hi)`` on the batch's blocks, one call per size class, put back
    together; None where :func:`find_blocks` finds that splitting does not pay (the caller then
    solves the batch whole)."""
    classes = find_blocks(action, G, h, lo, hi, max_share)
    if classes is None:
        return None
    clip = clip_to_box(action, lo, hi)
    answer, slack = clip, torch.zeros_like(h)
    severity = torch.zeros(action.shape[0], dtype=torch.long, device=action.device)
    for blocks in classes:
        answer, slack, severity = blocks.put_into(solve(*blocks.gather(action, G, h, lo, hi)), answer, slack, severity)
    status = _BY_SEVERITY[severity].to(torch.int8)
    infeasible = status == int(Status.INFEASIBLE)
    if not soft:  # a hard instance one of whose blocks failed executes the whole fallback
        failed = (infeasible | (status == int(Status.UNSOLVED))).unsqueeze(-1)
        answer = torch.where(failed, clip, answer)
    return Projection(answer, slack, infeasible, status)
