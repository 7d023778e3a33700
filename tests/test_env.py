"""make_env: the paper's settings on VMAS navigation, the UI and ED case studies, bad arguments."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from safe_torchrl import keys
from safe_torchrl.envs import make_env

POS, VEL, GOAL = slice(0, 2), slice(2, 4), slice(4, 6)


def _others(obs: torch.Tensor) -> torch.Tensor:
    """[*B, N, 4 + 2 + 2(N-1)] -> the other agents' relative positions [*B, N, N-1, 2]."""
    return obs[..., 6:].unflatten(-1, (-1, 2))


@pytest.fixture(scope="module")
def env3():
    env = make_env(16, seed=1)
    yield env
    env.close()


def test_settings_and_observation_layout(env3):
    td = env3.reset()
    obs = td.get(keys.OBSERVATION)
    assert obs.shape == (16, 3, 10)
    assert env3.full_action_spec[keys.ACTION].shape == (16, 3, 2)
    spec = env3.full_action_spec[keys.ACTION]
    assert torch.all(spec.space.low == -1) and torch.all(spec.space.high == 1)
    scenario = env3._env.scenario
    assert [a.shape.radius for a in scenario.world.agents] == [0.15] * 3
    # layout: position, velocity, own goal relative, the others relative (in agent order)
    pos = obs[..., POS]
    assert torch.all(obs[..., VEL] == 0)  # at rest after a reset
    goals = torch.stack([a.goal.state.pos for a in scenario.world.agents], 1)
    torch.testing.assert_close(obs[..., GOAL], goals - pos)
    for i in range(3):
        others = [j for j in range(3) if j != i]
        torch.testing.assert_close(_others(obs)[:, i], pos[:, others] - pos[:, i : i + 1])


def test_episode_length_is_300():
    env = make_env(2, seed=0)
    rollout = env.rollout(305, break_when_any_done=False)
    done = rollout.get(("next", "done")).squeeze(-1)
    steps = done.float().argmax(-1) + 1
    assert steps.tolist() == [300, 300]
    assert not done[:, :299].any()
    env.close()


def test_reward_matches_state_and_speed_cap(env3):
    torch.manual_seed(3)
    rollout = env3.rollout(60, break_when_any_done=False)  # random actions in [-1, 1]
    nobs = rollout.get(("next", *keys.OBSERVATION))
    reward = rollout.get(("next", *keys.REWARD)).squeeze(-1)  # [E, T, N], per agent
    goal_l1 = nobs[..., GOAL].abs().sum(-1)
    colliding = (torch.linalg.vector_norm(_others(nobs), dim=-1) < 0.30).sum(-1)
    torch.testing.assert_close(reward, -goal_l1 - 0.2 * colliding)
    assert not torch.allclose(reward[..., 0], reward[..., 1])  # not a shared reward
    speed = torch.linalg.vector_norm(nobs[..., VEL], dim=-1)
    assert speed.max() <= 0.2 + 1e-5
    assert speed.max() > 0.19  # the cap binds under random full actions


def _displacement_per_action(u_multiplier: float) -> torch.Tensor:
    """One step from rest with a small action: the displacement is linear in the action."""
    env = make_env(8, seed=0, u_multiplier=u_multiplier)
    td = env.reset()
    action = 0.2 * (2 * torch.rand(8, 3, 2) - 1)
    td.set(keys.ACTION, action)
    nxt = env.step(td).get("next")
    dp = nxt.get(keys.OBSERVATION)[..., POS] - td.get(keys.OBSERVATION)[..., POS]
    env.close()
    return dp / action


def test_control_authority_scales_the_displacement():
    torch.manual_seed(0)
    k5, k1 = _displacement_per_action(5.0), _displacement_per_action(1.0)
    # from rest, p' - p = k * u_multiplier * a with the same k for every agent and axis
    torch.testing.assert_close(k5, torch.full_like(k5, k5.mean().item()), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(k5 / k1, torch.full_like(k5, 5.0), rtol=1e-3, atol=1e-4)


def test_unsafe_init_allows_close_pairs_safe_never():
    for init, expect_close in (("safe", False), ("unsafe", True)):
        env = make_env(400, init=init, seed=2)
        pos = env.reset().get(keys.OBSERVATION)[..., POS]
        centre = torch.cdist(pos, pos) + 10 * torch.eye(3)
        too_close = (centre < 0.51).any(-1).any(-1)
        assert bool(too_close.any()) == expect_close, init
        if init == "unsafe":
            assert too_close.float().mean() > 0.2  # uniform in [-1, 1]^2: most draws have a pair < 0.51
        env.close()


def _particle_env_step(pos, vel, force, radius=0.15, dt=0.1, damping=0.25, max_speed=0.2, contact_force=100.0,
                       margin=1e-3):
    """One step of the multi-agent particle env (the authors' physics) for unit-mass agents, written
    from its formulas as an independent reference: a soft contact force on every pair, damping, the
    force, the speed cap, then the position."""
    force = force.clone()
    n = len(pos)
    for a in range(n):
        for b in range(a + 1, n):
            delta = pos[a] - pos[b]
            dist = delta.norm()
            penetration = torch.logaddexp(torch.zeros(()), -(dist - 2 * radius) / margin) * margin
            push = contact_force * delta / dist * penetration
            force[a], force[b] = force[a] + push, force[b] - push
    vel = vel * (1 - damping) + force * dt
    speed = vel.norm(dim=-1, keepdim=True)
    vel = torch.where(speed > max_speed, vel / speed * max_speed, vel)
    return pos + vel * dt, vel


@pytest.mark.parametrize("gap", [-0.1, -0.02, -0.001, 0.05])
def test_contact_dynamics_match_the_particle_env(gap):
    """Our agents push each other apart as the authors' particle env does (same force law and
    constants, to 1e-5 after a step), so physics cannot explain a difference in how often agents
    touch. Outside contact VMAS applies no force, where the particle env's soft force is at most
    0.07 (100 x 1e-3 x log 2) and gone a few 1e-3 away."""
    env = make_env(1, seed=0)
    td = env.reset()
    agents = _scenario(env).world.agents
    pos = torch.tensor([[0.0, 0.0], [0.3 + gap, 0.05], [-0.8, 0.7]]).double()
    pos[1] = pos[1] / pos[1].norm() * (0.3 + gap)
    vel = torch.tensor([[0.1, 0.05], [-0.15, 0.0], [0.0, -0.1]]).double()
    action = torch.tensor([[0.9, -0.3], [-1.0, 0.4], [0.2, 0.2]]).double()
    for agent, p, v in zip(agents, pos, vel):
        agent.set_pos(p.float()[None], batch_index=None)
        agent.set_vel(v.float()[None], batch_index=None)
    td.set(keys.ACTION, action.float()[None])
    env.step(td)
    expected_pos, expected_vel = _particle_env_step(pos, vel, 5.0 * action)
    got_pos = torch.stack([a.state.pos[0] for a in agents]).double()
    got_vel = torch.stack([a.state.vel[0] for a in agents]).double()
    tol = 1e-5
    torch.testing.assert_close(got_pos, expected_pos, atol=tol, rtol=0)
    torch.testing.assert_close(got_vel, expected_vel, atol=10 * tol, rtol=0)
    env.close()


def _goals(env) -> torch.Tensor:
    return torch.stack([agent.goal.state.pos for agent in _scenario(env).world.agents], 1)  # [B, N, 2]


def test_goal_separation_keeps_goals_apart_at_every_reset():
    """The authors' scenario resamples goals until every pair is 0.51 apart (``paper_*``); by
    default goals are uniform, and about 18% of episodes then have two goals closer than a
    collision (where agents parked on their goals collide on every step)."""
    def closest(goals):
        return (torch.cdist(goals, goals) + 10 * torch.eye(goals.shape[1])).amin((1, 2))

    uniform = make_env(2000, seed=3)
    uniform.reset()
    assert 0.15 < (closest(_goals(uniform)) < 0.30).float().mean() < 0.22
    uniform.close()
    env = make_env(400, goal_separation=0.51, seed=3)
    env.reset()
    assert closest(_goals(env)).min() >= 0.51
    before = _goals(env).clone()
    _scenario(env).reset_world_at(env_index=7)  # one env's reset, as after its episode ends
    after = _goals(env)
    assert not torch.equal(after[7], before[7]) and torch.equal(after[:7], before[:7])
    assert closest(after).min() >= 0.51
    box = after.abs().max()
    assert box <= 1.0
    env.close()


@pytest.mark.parametrize("d", [0.3, 1.0])
def test_disturbance_on_executed_action(d):
    torch.manual_seed(4)
    env = make_env(64, disturbance=d, seed=4)
    td = env.reset()
    action = torch.sign(torch.randn(64, 3, 2))  # full control authority
    td.set(keys.ACTION, action)
    executed = env.step(td).get(("next", *keys.EXECUTED_ACTION))
    diff = (executed - action).abs()
    assert diff.max() <= d + 1e-5
    assert diff.max() > 0.8 * d  # it is there, and about uniform in [-d, d]
    assert diff.mean() == pytest.approx(d / 2, rel=0.2)
    if d == 1.0:
        assert executed.abs().max() > 1.0  # not clipped back to the action bounds
    env.close()


def test_no_disturbance_executes_the_action(env3):
    td = env3.reset()
    action = 2 * torch.rand(16, 3, 2) - 1
    td.set(keys.ACTION, action)
    executed = env3.step(td).get(("next", *keys.EXECUTED_ACTION))
    torch.testing.assert_close(executed, action)


@pytest.mark.parametrize("n", [2, 5])
def test_other_agent_counts(n):
    env = make_env(4, n_agents=n, seed=0)
    check_env_specs(env)
    obs = env.reset().get(keys.OBSERVATION)
    assert obs.shape == (4, n, 4 + 2 + 2 * (n - 1))
    rollout = env.rollout(5)
    assert rollout.get(("next", *keys.REWARD)).shape == (4, 5, n, 1)
    env.close()


def test_check_env_specs_with_case_studies():
    for kwargs in ({}, {"init": "unsafe"}, {"disturbance": 1.0}):
        env = make_env(3, seed=0, **kwargs)
        check_env_specs(env)
        env.close()


@pytest.mark.parametrize("kwargs, needle", [
    ({"n_agents": 1}, "n_agents=1"),
    ({"init": "foo"}, "init='foo'"),
    ({"disturbance": -0.5}, "disturbance=-0.5"),
    ({"num_envs": 0}, "num_envs=0"),
])
def test_bad_arguments_name_the_value(kwargs, needle):
    kwargs = dict(kwargs)
    num_envs = kwargs.pop("num_envs", 2)
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(".", r"\.")):
        make_env(num_envs, **kwargs)


def test_time_out_is_truncation_not_termination():
    """At the horizon VMAS would say `terminated`; TorchRL's convention is `truncated` only."""
    env = make_env(3, max_steps=5, seed=0)
    rollout = env.rollout(5, break_when_any_done=False)
    flags = {k: rollout.get(("next", k)).squeeze(-1) for k in ("done", "terminated", "truncated")}
    assert not flags["terminated"].any()  # no agent is at its goal
    assert flags["truncated"][:, 4].all() and not flags["truncated"][:, :4].any()
    assert torch.equal(flags["done"], flags["terminated"] | flags["truncated"])
    env.close()


def _scenario(env):
    return env.base_env._env.scenario


def test_every_agent_at_its_goal_terminates():
    env = make_env(4, max_steps=50, seed=0)
    td = env.reset()
    agents = _scenario(env).world.agents
    for i, agent in enumerate(agents):  # goals far apart, so no contact force moves anyone
        agent.goal.set_pos(torch.tensor([0.8 * i - 0.8, 0.0]).expand(4, 2), batch_index=None)
        # every agent on its goal, but the last one in env 2 and 3
        pos = agent.goal.state.pos.clone()
        if i == len(agents) - 1:
            pos[2:] += 0.5
        agent.set_pos(pos, batch_index=None)
    td.set(keys.ACTION, torch.zeros(4, 3, 2))  # at rest, so nobody moves
    nxt = env.step(td).get("next")
    assert nxt.get("terminated").squeeze(-1).tolist() == [True, True, False, False]
    assert not nxt.get("truncated").any()
    assert nxt.get("done").squeeze(-1).tolist() == [True, True, False, False]
    env.close()
