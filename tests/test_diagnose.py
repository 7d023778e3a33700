"""safe_torchrl.diagnose replays a saved run's test phase exactly and sorts its new contacts by cause."""
import json

import pytest
import torch

from safe_torchrl import keys
from safe_torchrl.diagnose import CAUSES, STATIC_CAUSES, diagnose, main
from test_train import _cfg
from safe_torchrl.trainer import train


@pytest.mark.parametrize("strategy", ["none", "soft"])
def test_diagnose_replays_the_runs_test_phase(strategy, tmp_path):
    overrides = [f"safety={strategy}", "env.init=unsafe", "safety.margin=0.6", "test_episodes=16"]
    metrics = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "run")
    result = diagnose(tmp_path / "run")
    assert result["test_collisions_total"] == metrics["test/collisions_total"] > 0  # the same episodes
    if strategy == "soft":
        assert result["new_contacts"] == sum(result[c] for c in CAUSES)
        assert result["prediction_error_near_margin"]["pairs"] > 0
    assert main([str(tmp_path / "run"), "--json", str(tmp_path / "d.json")]) == 0
    assert json.loads((tmp_path / "d.json").read_text())[0]["new_contacts"] == result["new_contacts"]


def test_diagnose_sorts_a_static_kind_s_contacts_and_replays_the_training_noise(tmp_path):
    """give_way with a soft layer that barely resists (rho 1, no buffer beyond contact): under the
    training noise the wall contacts come, each sorted once, and slack is among the causes."""
    overrides = ["env=give_way", "safety=soft", "safety.rho=1", "safety.obstacle_margin=0.16", "test_episodes=16"]
    metrics = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "run")
    replay = diagnose(tmp_path / "run")["agent_obstacle"]
    assert replay["test_collisions_total"] == metrics["test/collisions/agent_obstacle/total"]
    noisy = diagnose(tmp_path / "run", noise=1.0)
    walls = noisy["agent_obstacle"]
    assert noisy["noise"] == 1.0 and walls["new_contacts"] > 0
    assert walls["new_contacts"] == sum(walls[c] for c in STATIC_CAUSES) and walls["slack"] > 0
    assert main([str(tmp_path / "run"), "--noise", "-1"]) == 2  # refused before any replay



def test_a_contact_force_is_told_from_control_in_vmas_own_physics():
    """VMAS simple_spread: two agents started overlapping are pushed apart faster than their own
    control can go (the world's top speed) and are marked, as touching before the push and as too
    fast after it; full control force alone never marks an agent, however long it pushes."""
    from torchrl.envs.utils import step_mdp

    from safe_torchrl.diagnose import pushed_agents
    from safe_torchrl.envs.tasks import make_vmas_env, task_geometry
    from safe_torchrl.envs.world import agent_state, top_speed, vmas_environment

    geometry = task_geometry(_cfg("env=simple_spread").env)
    top = top_speed(geometry, 0)
    assert top == pytest.approx(1 * 0.1 / 0.25)  # u / m * dt / drag
    env = make_vmas_env("simple_spread", 2, max_steps=100, seed=0)
    td = env.reset()
    world = vmas_environment(env).world
    for agent, x in zip(world.agents, (-0.1, 0.1, 1.5)):  # env 0: agents 0 and 1 overlap (contact at 0.3)
        agent.set_pos(torch.tensor([[x, 0.0], [20 * x, 3.0]]), batch_index=None)  # env 1: all apart
        agent.set_vel(torch.zeros(2, 2), batch_index=None)
    assert pushed_agents(agent_state(world), geometry).tolist() == [[True, True, False], [False, False, False]]
    action = torch.zeros(2, 3, 2)
    action[1, :, 0] = 1.0  # env 1: every agent at full force along x, side by side
    for step in range(50):
        td = env.step(td.set(keys.ACTION, action))
        state = td["next", *keys.AGENT_STATE]
        pushed = pushed_agents(state, geometry)
        if step == 0:
            assert pushed[0].tolist() == [True, True, False] and state[0, :2, 2:4].norm(dim=-1).min() > 2 * top
        assert not pushed[1].any()
        td = step_mdp(td)
    assert state[1, :, 2].min() > 0.99 * top  # full force has reached the top speed, and no further
