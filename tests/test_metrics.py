"""Episode metrics: collisions split into inherited (reset overlaps) and new, across batches."""
import torch
from tensordict import TensorDict

from safe_torchrl import keys
from safe_torchrl.metrics import EpisodeTracker, summarize

R = 0.15  # collision when centres are closer than 0.3


def _obs(*positions):
    """One state of 3 agents from their positions -> observation [3, 10] (positions at 0:2)."""
    obs = torch.zeros(3, 10)
    obs[:, :2] = torch.tensor(positions, dtype=torch.float32)
    return obs


FAR = [(-1.0, 0.0), (0.0, 0.0), (1.0, 0.0)]
OVERLAP_01 = [(0.0, 0.0), (0.1, 0.0), (1.0, 0.0)]  # pair (0, 1) in contact
OVERLAP_12 = [(-1.0, 0.0), (0.5, 0.0), (0.6, 0.0)]  # pair (1, 2) in contact


def _batch(states, done):
    """A batch [1, T] whose root holds states[t] and next holds states[t + 1]."""
    T = len(states) - 1
    obs = torch.stack([_obs(*s) for s in states])
    return TensorDict({
        keys.OBSERVATION: obs[:-1].unsqueeze(0),
        ("next", *keys.OBSERVATION): obs[1:].unsqueeze(0),
        ("next", *keys.REWARD): torch.zeros(1, T, 3, 1),
        ("next", "done"): torch.tensor(done).reshape(1, T, 1),
    }, batch_size=[1, T])


def test_reset_overlap_is_inherited_until_the_pair_separates_then_new():
    # reset in contact (0, 1): 2 inherited steps, separates, collides again (new), and (1, 2) new
    states = [OVERLAP_01, OVERLAP_01, OVERLAP_01, FAR, OVERLAP_01, OVERLAP_12]
    tracker = EpisodeTracker(1, R)
    episodes = tracker.update(_batch(states, [False, False, False, False, True]))
    assert episodes.collisions == [4] and episodes.collisions_inherited == [2]
    metrics = summarize(episodes, "train")
    assert (metrics["train/collisions_inherited"], metrics["train/collisions_new"]) == (2, 2)


def test_split_carries_across_batches_and_restarts_with_each_episode():
    tracker = EpisodeTracker(1, R)
    # episode 1 starts overlapping and is still overlapping at the end of batch 1
    first = tracker.update(_batch([OVERLAP_01, OVERLAP_01, OVERLAP_01], [False, False]))
    assert len(first) == 0
    # batch 2: one more inherited step; then (0, 1) separates while (1, 2) touches (new), done.
    # Episode 2 resets with (1, 2) in contact (after a done the root state is the reset state):
    # one inherited step, then apart.
    second = tracker.update(_batch([OVERLAP_01, OVERLAP_01, OVERLAP_12, OVERLAP_12, FAR],
                                   [False, True, False, True]))
    assert second.collisions == [4, 1] and second.collisions_inherited == [3, 1]
