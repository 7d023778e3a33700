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


def test_episode_lengths_carry_across_batches_and_a_mask_drops_a_blocks_tail():
    tracker = EpisodeTracker(1, R)
    assert len(tracker.update(_batch([FAR] * 3, [False, False]))) == 0
    episodes = tracker.update(_batch([FAR] * 4, [False, True, False]))  # 4 steps end; 1 step in flight
    assert episodes.steps == [4]
    # The next block starts with a reset, and its steps after the first done are masked (collection=episodes):
    # the in-flight step above still counts (it is that episode's), then 2 kept steps of a new one, then 2 dropped.
    masked = tracker.update(_batch([OVERLAP_01, OVERLAP_01, FAR, OVERLAP_01, OVERLAP_01], [True, False, True, False]),
                            mask=torch.tensor([[True, True, True, False]]))
    assert masked.steps == [2, 2] and masked.collisions == [1, 1] and masked.collisions_inherited == [0, 0]
    assert summarize(masked, "train")["train/episode_steps_mean"] == 2
    # After the masked tail the next counted step opens an episode: its reset overlap is inherited.
    after = tracker.update(_batch([OVERLAP_01, OVERLAP_01], [True]))
    assert after.collisions == [1] and after.collisions_inherited == [1] and after.steps == [1]


def test_a_count_axis_starts_at_zero_with_plain_ticks(tmp_path):
    """One collision in a run: the axis is 0..1+, not an autoscaled 0.96-1.04; large counts read
    as plain integers (no offset or scientific notation)."""
    import matplotlib.pyplot as plt

    from safe_torchrl.plots import count_axis

    for top, values in ((1, [0, 0, 1, 1]), (59906, [59000, 59500, 59906, 59906])):
        fig, ax = plt.subplots()
        ax.plot(range(4), values)
        count_axis(ax, top)
        fig.canvas.draw()
        low, high = ax.get_ylim()
        assert low == 0 and high >= top
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert all("e" not in label and "x10" not in label for label in labels)
        assert ax.yaxis.get_offset_text().get_text() == ""
        plt.close(fig)


def test_the_table_file_says_what_its_cells_are_and_marks_thin_groups():
    from safe_torchrl.report import Collection, Group, legend

    thin = Group({}, runs=[{"seed": 0, "config": {"seed": 0}}])
    text = legend(Collection([thin], []))
    assert "95% t-interval" in text and "mean over the group's seeds" in text
    assert "Fewer than 3 seeds" in text


def test_count_intervals_in_the_table_stop_at_zero():
    from safe_torchrl.report import is_count, mean_ci

    assert mean_ci([0.0, 0.0, 3.0], floor=0.0).startswith("1 (0, ")
    assert mean_ci([0.0, 0.0, 3.0]).startswith("1 (-")  # a reward may be negative: no floor
    assert is_count("test/collisions_total") and not is_count("train/reward_mean")
