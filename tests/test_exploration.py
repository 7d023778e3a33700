"""The authors' OU exploration noise (dt = 1 per env step), measured through a real collector."""
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import InitTracker
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_torchrl import keys
from safe_torchrl.envs import make_env
from safe_torchrl.exploration import OrnsteinUhlenbeckNoise, linear_schedule, ou_step_std


class _Zero(torch.nn.Module):
    def forward(self, obs):
        return torch.zeros(*obs.shape[:-1], 2)


def _zero_actor():
    return TensorDictModule(_Zero(), in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])


def test_closed_form_std():
    # the paper's theta 0.15, sigma 0.7: 0.70 / 1.30 / 1.33 at steps 1 / 10 / 50
    assert ou_step_std(1, 0.15, 0.7) == pytest.approx(0.7)
    assert ou_step_std(10, 0.15, 0.7) == pytest.approx(1.303, abs=1e-3)
    assert ou_step_std(50, 0.15, 0.7) == pytest.approx(0.7 / math.sqrt(2 * 0.15 - 0.15**2), rel=1e-6)


def test_noise_std_per_step_in_a_collector_matches_the_closed_form():
    """A zero actor in a TorchRL collector: the recorded noise at steps 1, 10, 50 of every
    episode has the closed-form std, and the executed action is the noise clipped."""
    torch.manual_seed(0)
    envs, steps = 1000, 60
    env = make_env(envs, max_steps=30, seed=0).append_transform(InitTracker())
    noise = OrnsteinUhlenbeckNoise(theta=0.15, sigma_init=0.7, sigma_end=0.7)
    collector = Collector(env, TensorDictSequential(_zero_actor(), noise), frames_per_batch=envs * steps,
                          total_frames=envs * steps)
    batch = next(iter(collector))
    collector.shutdown()
    x = batch.get(keys.EXPLORATION_NOISE)  # [E, T, N, 2]
    # two episodes of 30 steps each: the process restarts at step 30
    for t in (1, 10, 30):
        for start in (0, 30):
            std = x[:, start + t - 1].std().item()
            assert std == pytest.approx(ou_step_std(t, 0.15, 0.7), rel=0.03), (start, t, std)
    torch.testing.assert_close(batch.get(keys.ACTION), x.clamp(-1, 1))
    # successive steps are correlated as the AR(1) process says: x_t = 0.85 x_{t-1} + 0.7 e
    resid = x[:, 11] - 0.85 * x[:, 10]
    assert resid.std().item() == pytest.approx(0.7, rel=0.03)
    assert (resid * x[:, 10]).mean().abs().item() < 0.03


def test_sigma_is_annealed_linearly_once_per_iteration():
    noise = OrnsteinUhlenbeckNoise(sigma_init=0.7, sigma_end=0.05, annealing_steps=5)
    assert [round(noise.anneal(i), 6) for i in range(7)] == [0.7, 0.5375, 0.375, 0.2125, 0.05, 0.05, 0.05]
    assert linear_schedule(0.7, 0.05, 0, 1) == 0.7  # a one-iteration run explores at sigma_init


def test_annealed_sigma_reaches_the_collector():
    """The collector runs the very module the trainer anneals."""
    torch.manual_seed(1)
    env = make_env(200, max_steps=5, seed=1).append_transform(InitTracker())
    noise = OrnsteinUhlenbeckNoise(sigma_init=0.7, sigma_end=0.05, annealing_steps=2)
    collector = Collector(env, TensorDictSequential(_zero_actor(), noise), frames_per_batch=200 * 5,
                          total_frames=2 * 200 * 5)
    stds = []
    noise.anneal(0)
    for i, batch in enumerate(collector):
        stds.append(batch.get(keys.EXPLORATION_NOISE)[:, 0].std().item())  # first step: std = sigma
        noise.anneal(i + 1)
    collector.shutdown()
    assert stds[0] == pytest.approx(0.7, rel=0.08) and stds[1] == pytest.approx(0.05, rel=0.08)


def test_no_noise_when_deterministic_and_restart_at_init():
    noise = OrnsteinUhlenbeckNoise(sigma_init=0.5, sigma_end=0.5)
    td = TensorDict({keys.ACTION: torch.zeros(4, 3, 2), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(noise(td.clone()).get(keys.ACTION), torch.zeros(4, 3, 2))
    noise(td.clone())
    noise.state = torch.full((4, 3, 2), 100.0)
    restart = torch.tensor([[True], [False], [True], [False]])
    out = noise(td.clone().set("is_init", restart)).get(keys.EXPLORATION_NOISE)
    assert out[[0, 2]].abs().max() < 5 * 0.5  # one fresh step from 0
    assert (out[[1, 3]] - 85.0).abs().max() < 5 * 0.5  # x + theta (0 - x) + noise, from 100
    with pytest.raises(ValueError, match="theta=0"):
        OrnsteinUhlenbeckNoise(theta=0)


def test_the_noise_takes_an_action_spec_and_steps_by_frames():
    """TorchRL's exploration conventions: bounds from an action spec, step(frames) annealing."""
    from torchrl.data import Bounded

    spec = Bounded(low=-0.5, high=0.5, shape=(3, 2))
    noise = OrnsteinUhlenbeckNoise(spec=spec, sigma_init=1.0, sigma_end=0.0, annealing_steps=11)
    assert (noise.low, noise.high) == (-0.5, 0.5)
    noise.step(5)
    assert noise.sigma == pytest.approx(0.5)
    noise.step(100)
    assert noise.sigma == 0.0
    noise.anneal(0)
    noise.step()
    assert noise.sigma == pytest.approx(0.9)
