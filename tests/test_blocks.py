"""The batched backend's split into independent blocks (safe_torchrl.safety.solvers.blocks).

A large team's pair rows couple few coordinates: the batch is solved block by block. Checked
against CLARABEL on each whole instance (an independent reference), against the same backend
solving the batch whole (answer, slack, status and gradients), and on a hand-made batch whose
blocks are known.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from safe_torchrl.safety import project
from safe_torchrl.safety.solvers import batched
from safe_torchrl.safety.solvers.blocks import find_blocks
from safe_torchrl.safety.solvers.result import Status
from test_batched_solver import RHO, _clarabel, instance_gradcheck

WHOLE = dataclasses.replace(batched.OPTIONS, blocks_min_n=0)
SPLIT = dataclasses.replace(batched.OPTIONS, blocks_min_n=1)  # split whatever the batch's size


@pytest.fixture
def split(monkeypatch):
    """The backend splitting every batch it can (the default splits large ones only)."""
    monkeypatch.setattr(batched, "OPTIONS", SPLIT)


def pair_problems(rng: np.random.Generator, batch: int, agents: int, k: int, *, infeasible: int = 0):
    """Rows of pairs of agents (4 nonzeros: g on one agent's action, about -g on the other's),
    in the box [-1, 1]: 15% near a pair's current action (some violated), the rest far (the
    box cannot violate them). The first ``infeasible`` instances get a contradicting pair of rows."""
    n = 2 * agents
    G = np.zeros((batch, k, n))
    h = np.zeros((batch, k))
    a0 = rng.uniform(-1.3, 1.3, size=(batch, n))
    for b in range(batch):
        for r in range(k):
            i = rng.integers(agents)
            j = (i + rng.integers(1, 3)) % agents
            g = rng.normal(size=2)
            G[b, r, 2 * i:2 * i + 2] = g
            G[b, r, 2 * j:2 * j + 2] = -g + 0.1 * rng.normal(size=2)
            near = rng.random() < 0.15
            h[b, r] = G[b, r] @ a0[b] - rng.uniform(0, 0.5) if near else np.abs(G[b, r]).sum() + rng.uniform(0.1, 1)
    for b in range(infeasible):
        G[b, 0], G[b, 1] = 0.0, 0.0
        G[b, 0, 0:4] = [1.0, 0.5, -1.0, 0.0]
        G[b, 1] = -G[b, 0]
        h[b, 0], h[b, 1] = -0.1, -0.1  # g a <= -0.1 and g a >= 0.1
    low, high = -np.ones((batch, n)), np.ones((batch, n))
    return a0, G, h, low, high


def _project(a0, G, h, low, high, soft, **kwargs):
    return project(a0, G, h, soft=soft, rho=RHO / 2, low=low, high=high, solver="batched", **kwargs)


@pytest.mark.parametrize("soft", [False, True])
def test_pair_rows_are_split_and_match_clarabel(soft, split):
    """16 agents (n = 32), 48 pair rows: solved in blocks, each instance as CLARABEL solves it whole."""
    rng = np.random.default_rng(3 + soft)
    arrays = pair_problems(rng, 10, 16, 48, infeasible=0 if soft else 3)
    a0, G, h, low, high = (torch.tensor(x) for x in arrays)
    classes = find_blocks(a0, G, h, low, high, batched.OPTIONS.blocks_max_share)
    assert classes is not None and sum(b.instance.numel() for b in classes) > a0.shape[0]  # more blocks than instances
    assert classes[0].coords.shape[1] <= 8 < a0.shape[1]
    out = _project(a0, G, h, low, high, soft)
    for i in range(a0.shape[0]):
        ref, ref_infeasible = _clarabel(*(x[i] for x in arrays), soft)
        assert bool(out.infeasible[i]) == ref_infeasible
        assert ref_infeasible or soft or i >= 3  # the contradicting pairs are found
        if ref_infeasible:
            torch.testing.assert_close(out.action[i], a0[i].clamp(-1, 1), rtol=0, atol=0)  # the whole fallback
        else:
            assert np.abs(out.action[i].numpy() - ref).max() <= 1e-6


@pytest.mark.parametrize("soft", [False, True])
def test_blocks_give_the_whole_solves_answer_and_gradients(soft, monkeypatch):
    rng = np.random.default_rng(11 + soft)
    a0, G, h, low, high = (torch.tensor(x) for x in pair_problems(rng, 30, 12, 40, infeasible=0 if soft else 4))
    assert find_blocks(a0, G, h, low, high, batched.OPTIONS.blocks_max_share)
    a0.requires_grad_(), h.requires_grad_()
    weights = torch.randn(30, 24, dtype=torch.float64)
    results = []
    for options in (SPLIT, WHOLE):
        monkeypatch.setattr(batched, "OPTIONS", options)
        out = _project(a0, G, h, low, high, soft)
        results.append((out, torch.autograd.grad((out.action * weights).sum(), (a0, h))))
    (split, split_grads), (whole, whole_grads) = results
    torch.testing.assert_close(split.action, whole.action, rtol=0, atol=1e-9)
    torch.testing.assert_close(split.slack, whole.slack, rtol=0, atol=1e-9)
    assert torch.equal(split.status, whole.status) and torch.equal(split.infeasible, whole.infeasible)
    for a, b in zip(split_grads, whole_grads):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-8)


@pytest.mark.parametrize("soft", [False, True])
def test_the_blocks_gradient_matches_finite_differences(soft, split):
    rng = np.random.default_rng(21 + soft)
    a0, G, h, low, high = (torch.tensor(x) for x in pair_problems(rng, 3, 8, 16))
    assert find_blocks(a0, G, h, low, high, batched.OPTIONS.blocks_max_share)  # split, into some blocks
    a0.requires_grad_(), h.requires_grad_()

    def f(a0_, h_):
        return _project(a0_, G, h_, low, high, soft).action

    assert instance_gradcheck(f, (a0, h), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_a_wanted_gradient_of_G_is_the_whole_solves():
    """A block leaves out the zeros that couple it to other blocks, whose derivatives are not zero:
    with G's gradient wanted the batch is solved whole, and a structural zero gets its gradient."""
    rng = np.random.default_rng(5)
    a0, G, h, low, high = (torch.tensor(x) for x in pair_problems(rng, 6, 12, 30))
    grads = []
    for options in (SPLIT, WHOLE):
        Gx = G.clone().requires_grad_()
        out = batched.solve(a0, Gx, h, soft=True, rho=RHO / 2, low=low, high=high, options=options)
        grads.append(torch.autograd.grad(out.action.square().sum(), Gx)[0])
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-10)
    assert (grads[0][G == 0] != 0).any()


def _hand_made():
    """One instance, 4 agents (n = 8): agents 0-1 with a row violated at the clip, 2-3 with a row
    the clip meets, a row of 1-2 the box cannot violate; agent coordinates 2i, 2i + 1."""
    a0 = torch.tensor([[0.5, 0.0, 0.5, 0.0, -0.5, 0.0, 0.5, 0.0]], dtype=torch.float64)
    G = torch.zeros(1, 3, 8, dtype=torch.float64)
    G[0, 0, [0, 2]] = torch.tensor([1.0, 1.0], dtype=torch.float64)  # a_0x + a_1x <= 0.2: violated (1.0)
    G[0, 1, [4, 6]] = torch.tensor([1.0, -1.0], dtype=torch.float64)  # a_2x - a_3x <= 0: met (-1.0)
    G[0, 2, [3, 5]] = torch.tensor([0.1, 0.1], dtype=torch.float64)  # at most 0.2 in the box, <= 5
    h = torch.tensor([[0.2, 0.0, 5.0]], dtype=torch.float64)
    return a0, G, h, -torch.ones_like(a0), torch.ones_like(a0)


def test_only_the_unsafe_component_is_solved():
    a0, G, h, low, high = _hand_made()
    (blocks,) = find_blocks(a0, G, h, low, high, max_share=1.0)
    assert blocks.instance.tolist() == [0]
    assert blocks.coords[blocks.coord_valid].tolist() == [0, 2]
    assert blocks.rows[blocks.row_valid].tolist() == [0]
    out = batched.solve(a0, G, h, soft=False, rho=1.0, low=low, high=high, options=SPLIT)
    expected = a0.clone()
    expected[0, [0, 2]] = 0.1  # the projection onto a_0x + a_1x = 0.2
    torch.testing.assert_close(out.action, expected, rtol=0, atol=1e-12)
    assert out.status.tolist() == [int(Status.SOLVED)]


def test_one_infeasible_block_gives_the_whole_instance_the_fallback():
    a0, G, h, low, high = _hand_made()
    G[0, 1, [4, 6]] = torch.tensor([1.0, 0.0], dtype=torch.float64)
    h[0, 1] = -2.0  # a_2x <= -2: impossible in the box, in a block of its own
    (blocks,) = find_blocks(a0, G, h, low, high, max_share=1.0)
    assert blocks.instance.numel() == 2
    out = batched.solve(a0, G, h, soft=False, rho=1.0, low=low, high=high, options=SPLIT)
    assert out.status.tolist() == [int(Status.INFEASIBLE)] and bool(out.infeasible[0])
    assert torch.equal(out.action, a0.clamp(-1, 1))  # the other block's projection is not executed either


def test_a_row_that_weighs_nothing_is_left_to_the_whole_solver():
    a0, G, h, low, high = _hand_made()
    h[0, 2] = -1.0
    G[0, 2] = 0.0  # 0 <= -1
    assert find_blocks(a0, G, h, low, high, max_share=1.0) is None
    out = batched.solve(a0, G, h, soft=False, rho=1.0, low=low, high=high, options=SPLIT)
    assert out.status.tolist() == [int(Status.INFEASIBLE)]
