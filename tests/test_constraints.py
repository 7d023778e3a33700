"""Constraint signals and the collision counter on hand-placed agents."""
from __future__ import annotations

import math

import pytest
import torch

from safe_torchrl.constraints import CollisionAvoidance, count_collisions, ordered_pairs, pairwise_distances

# A 3-4-5 triangle: d01 = 3, d02 = 4, d12 = 5.
TRIANGLE = torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])


def test_ordered_pairs_row_major_and_count():
    for n in (2, 3, 4, 6):
        i, j = ordered_pairs(n)
        expected = [(a, b) for a in range(n) for b in range(n) if a != b]
        assert list(zip(i.tolist(), j.tolist())) == expected
        assert len(expected) == n * (n - 1)


def test_pairwise_distances_three_agents():
    d = pairwise_distances(TRIANGLE)
    # pairs (0,1), (0,2), (1,0), (1,2), (2,0), (2,1)
    assert d.tolist() == [3.0, 4.0, 3.0, 5.0, 4.0, 5.0]


def test_pairwise_distances_four_agents_batched():
    square = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # unit square, corners in order
    batch = torch.stack([square, 2 * square])  # [2, 4, 2]
    d = pairwise_distances(batch)
    assert d.shape == (2, 12)
    s2 = math.sqrt(2)
    expected = []
    for a in range(4):
        for b in range(4):
            if a != b:
                expected.append(s2 if (a - b) % 2 == 0 else 1.0)  # opposite corners are diagonal
    torch.testing.assert_close(d[0], torch.tensor(expected))
    torch.testing.assert_close(d[1], 2 * torch.tensor(expected))
    # extra leading batch dims pass through
    assert pairwise_distances(batch[None].expand(5, 2, 4, 2)).shape == (5, 2, 12)


def test_count_collisions_hand_placed():
    r = 0.15  # collision = centre distance < 0.30
    # 3 agents: 0-1 at 0.29 (collide), 1-2 at 0.31 (not), 0-2 at 0.60 (not)
    three = torch.tensor([[0.0, 0.0], [0.29, 0.0], [0.60, 0.0]])
    assert count_collisions(three, r).item() == 1
    # 4 agents in a 0.2-square: 4 sides collide, diagonals 0.283 < 0.3 collide too -> all 6 pairs
    four = 0.2 * torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert count_collisions(four, r).item() == 6
    # 4 agents in a 0.25-square: sides 0.25 collide, diagonals 0.354 do not -> 4
    assert count_collisions(1.25 * four, r).item() == 4
    # exactly 2r apart is not a collision (strict <)
    touching = torch.tensor([[0.0, 0.0], [0.5, 0.0]])
    assert count_collisions(touching, 0.25).item() == 0
    # batched: [3 envs, 3 agents, 2]
    batch = torch.stack([three, TRIANGLE, torch.zeros(3, 2)])
    counts = count_collisions(batch, r)
    assert counts.tolist() == [1, 0, 3]
    assert counts.dtype == torch.int64


def test_collision_avoidance_signal_and_bound():
    ca = CollisionAvoidance(3, margin=0.4, agent_radius=0.15)
    assert ca.num_constraints == 6
    assert ca.bound == pytest.approx(-0.4)
    # observations with extra features after the position: the signal reads only the position
    obs = torch.cat([TRIANGLE, torch.randn(3, 8)], dim=-1)[None]  # [1, 3, 10]
    c = ca.signal(obs)
    assert c.shape == (1, 6)
    assert c[0].tolist() == [-3.0, -4.0, -3.0, -5.0, -4.0, -5.0]
    # safe (c <= C) exactly when the distance is >= margin
    close = torch.tensor([[[0.0, 0.0], [0.3, 0.0], [5.0, 5.0]]])
    safe = ca.signal(close) <= ca.bound
    assert safe[0].tolist() == [False, True, False, True, True, True]


def test_margin_below_collision_distance_names_the_value():
    with pytest.raises(ValueError, match=r"margin=0\.25"):
        CollisionAvoidance(3, margin=0.25, agent_radius=0.15)
    CollisionAvoidance(3, margin=0.30, agent_radius=0.15)  # exactly 2r is allowed


@pytest.mark.parametrize("n", [0, 1])
def test_fewer_than_two_agents_names_the_value(n):
    with pytest.raises(ValueError, match=f"n_agents={n}"):
        CollisionAvoidance(n)


# --------------------------------------------------------------------------- neighbour rows

# Five agents on a line at 0, 1, 3, 7, 12: no ties, every agent's nearest and second nearest known.
LINE = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [7.0, 0.0], [12.0, 0.0]])


def _pairs(rows, b=None):
    i, j, active = (rows.i, rows.j, rows.active) if b is None else (rows.i[b], rows.j[b], rows.active[b])
    return [(a, c) for a, c, on in zip(i.tolist(), j.tolist(), active.tolist()) if on]


def test_without_neighbours_the_rows_are_every_ordered_pair_as_before():
    c = CollisionAvoidance(4)
    obs = torch.randn(3, 4, 6)
    rows = c.rows(obs)
    assert rows.dense and rows.active.all() and c.num_constraints == 12
    assert _pairs(rows) == list(zip(*(t.tolist() for t in ordered_pairs(4))))
    assert torch.equal(c.signal(obs), -pairwise_distances(obs[..., :2]))
    assert rows.index.tolist() == list(range(12))


def test_k_nearest_rows_hand_placed():
    c = CollisionAvoidance(5, 0.33, neighbours_k=2)
    rows = c.rows(LINE[None])
    assert c.num_constraints == 10 and rows.active.all()
    expected = {(0, 1), (0, 2), (1, 0), (1, 2), (2, 1), (2, 0), (3, 2), (3, 4), (4, 3), (4, 2)}
    assert set(_pairs(rows, 0)) == expected
    distance = torch.cdist(LINE, LINE)
    torch.testing.assert_close(c.signal(LINE[None], rows)[0], -distance[rows.i[0], rows.j[0]])
    # index: each row's position among the ordered pairs
    i, j = ordered_pairs(5)
    assert all((i[k].item(), j[k].item()) == (a, b) for k, a, b in zip(rows.index[0].tolist(), rows.i[0].tolist(),
                                                                         rows.j[0].tolist()))


def test_unordered_rows_keep_each_pair_once_and_pad():
    c = CollisionAvoidance(5, 0.33, neighbours_k=1, unordered=True)
    rows = c.rows(LINE[None])
    # nearest: 0->1, 1->0, 2->1, 3->2, 4->3: pairs {0,1}, {1,2}, {2,3}, {3,4}; one padding row
    assert c.num_constraints == 5
    assert _pairs(rows, 0) == [(0, 1), (1, 2), (2, 3), (3, 4)] and rows.active[0].sum() == 4


def test_radius_rows_and_the_radius_must_exceed_the_margin():
    c = CollisionAvoidance(5, 0.33, neighbours_radius=2.5, unordered=True)
    assert c.num_constraints == 10
    assert _pairs(c.rows(LINE[None]), 0) == [(0, 1), (1, 2)]
    both = CollisionAvoidance(5, 0.33, neighbours_k=1, neighbours_radius=2.5)
    assert set(_pairs(both.rows(LINE[None]), 0)) == {(0, 1), (1, 0), (2, 1)}
    with pytest.raises(ValueError, match="neighbours_radius=0.3 must exceed the margin"):
        CollisionAvoidance(5, 0.33, neighbours_radius=0.3)
    with pytest.raises(ValueError, match="neighbours_k=5"):
        CollisionAvoidance(5, 0.33, neighbours_k=5)


def test_neighbour_rows_follow_each_env_of_a_batch():
    c = CollisionAvoidance(5, 0.33, neighbours_k=1)
    flipped = LINE.flip(0)  # the same line, agents numbered from the other end
    rows = c.rows(torch.stack([LINE, flipped]))
    assert set(_pairs(rows, 0)) == {(0, 1), (1, 0), (2, 1), (3, 2), (4, 3)}
    assert set(_pairs(rows, 1)) == {(0, 1), (1, 2), (2, 3), (3, 4), (4, 3)}


@pytest.mark.parametrize("n,k", [(5, 2), (20, 4), (9, 8)])
def test_k_nearest_rows_are_the_generic_selections_rows(n, k):
    """The k-nearest ordered rows are built directly; the generic candidate selection (here forced
    by a radius no pair reaches) gives the same rows in the same order."""
    torch.manual_seed(n)
    obs = torch.randn(6, n, 6) * 2
    direct = CollisionAvoidance(n, 0.33, neighbours_k=k).rows(obs)
    generic = CollisionAvoidance(n, 0.33, neighbours_k=k, neighbours_radius=1e9).rows(obs)
    assert all(torch.equal(a, b) for a, b in zip(direct[:4], generic[:4])) and not direct.dense
