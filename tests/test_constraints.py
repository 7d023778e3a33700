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
