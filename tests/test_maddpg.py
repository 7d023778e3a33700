"""MADDPG parts: the actor update's gradient isolation, critic inputs, exploration."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import DDPGLoss, ValueEstimators

from safe_torchrl import keys
from safe_torchrl.algorithms.common import STATE_ACTION_VALUE, make_actor
from safe_torchrl.algorithms.maddpg import make_critic, make_loss, own_action_only

N, OBS, ACT, B = 3, 10, 2, 16


def _batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        keys.OBSERVATION: torch.randn(B, N, OBS, generator=g),
        keys.ACTION: torch.rand(B, N, ACT, generator=g) * 2 - 1,
        ("next", *keys.OBSERVATION): torch.randn(B, N, OBS, generator=g),
        ("next", *keys.REWARD): torch.randn(B, N, 1, generator=g),
        ("next", *keys.DONE): torch.zeros(B, N, 1, dtype=torch.bool),
        ("next", keys.AGENTS, "terminated"): torch.zeros(B, N, 1, dtype=torch.bool),
        ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
        ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool),
    }, batch_size=[B])


def _parts(seed=0):
    torch.manual_seed(seed)
    return make_actor(N, OBS, ACT, [8]), make_critic(N, OBS, ACT, [16])


def _actor_grads(loss, data):
    loss_actor, _ = loss.loss_actor(data)
    params = loss.actor_network_params.flatten_keys()
    names = list(params.keys())
    grads = torch.autograd.grad(loss_actor, [params[k] for k in names])
    return dict(zip(names, grads))


def _perturb_agent(loss, agent):
    with torch.no_grad():
        for p in loss.actor_network_params.flatten_keys().values():
            p[agent].add_(torch.randn_like(p[agent]))


def test_own_action_only_places_own_action_on_the_diagonal():
    own, other = torch.randn(4, N, ACT), torch.randn(4, N, ACT)
    joint = own_action_only(own, other)
    assert joint.shape == (4, N, N, ACT)
    for i in range(N):
        for j in range(N):
            assert torch.equal(joint[:, i, j], own[:, j] if i == j else other[:, j])


def test_row_critic_matches_the_shared_joint_action_critic():
    """Q_i on row i of the per-critic joint actions equals Q_i on that joint action."""
    _, critic = _parts()
    data = _batch()
    per_critic = own_action_only(torch.randn(B, N, ACT), data.get(keys.ACTION))
    q_rows = critic(data.clone().set(keys.ACTION, per_critic)).get(STATE_ACTION_VALUE)
    for i in range(N):
        q_i = critic(data.clone().set(keys.ACTION, per_critic[:, i])).get(STATE_ACTION_VALUE)[:, i]
        torch.testing.assert_close(q_rows[:, i], q_i)


@pytest.mark.parametrize("agent", range(N))
def test_maddpg_actor_gradient_flows_through_own_action_only(agent):
    """The gradient for actor i depends on Q_i's dependence on a_i only: changing the
    other actors' weights leaves it unchanged (the other actions are replay actions)."""
    actor, critic = _parts()
    loss = make_loss(actor, critic, gamma=0.99)
    data = _batch()
    before = _actor_grads(loss, data)
    for other in range(N):
        if other != agent:
            _perturb_agent(loss, other)
    after = _actor_grads(loss, data)
    for name in before:
        torch.testing.assert_close(before[name][agent], after[name][agent])


def test_plain_ddpg_loss_leaks_gradient_across_agents():
    """Control: TorchRL's DDPGLoss alone couples the actors, which the override removes."""
    actor, critic = _parts()
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.set_keys(state_action_value=STATE_ACTION_VALUE, reward=keys.REWARD, done=keys.DONE,
                  terminated=(keys.AGENTS, "terminated"))
    data = _batch()
    before = _actor_grads(loss, data)
    _perturb_agent(loss, 1)
    after = _actor_grads(loss, data)
    assert any(not torch.allclose(before[k][0], after[k][0]) for k in before)


def test_maddpg_actor_gradient_matches_a_per_agent_reference():
    """d loss / d theta_i equals the gradient of -mean_b Q_i(x, pi_i(x_i), a_-i) / N."""
    actor, critic = _parts()
    loss = make_loss(actor, critic, gamma=0.99)
    data = _batch()
    grads = _actor_grads(loss, data)
    params = loss.actor_network_params.flatten_keys()
    with loss.actor_network_params.to_module(loss.actor_network):
        policy = loss.actor_network(data.clone()).get(keys.ACTION)
    for i in range(N):
        joint = data.get(keys.ACTION).clone()
        joint[:, i] = policy[:, i]
        with loss.value_network_params.detach().to_module(loss.value_network):
            q = loss.value_network(data.clone().set(keys.ACTION, joint)).get(STATE_ACTION_VALUE)[:, i]
        ref = torch.autograd.grad(-q.mean() / N, list(params.values()), retain_graph=True)
        for name, g in zip(params.keys(), ref):
            torch.testing.assert_close(grads[name][i], g[i], rtol=1e-5, atol=1e-7)


def test_critic_loss_is_ddpg_td0():
    """The value loss is TorchRL's TD(0) with the target critic and target actor."""
    actor, critic = _parts()
    loss = make_loss(actor, critic, gamma=0.9)
    data = _batch()
    loss_value, meta = loss.loss_value(data)
    with loss.target_actor_network_params.to_module(loss.actor_network):
        next_td = loss.actor_network(data.get("next").clone())
    with loss.target_value_network_params.to_module(loss.value_network):
        next_q = loss.value_network(next_td).get(STATE_ACTION_VALUE)
    target = data.get(("next", *keys.REWARD)) + 0.9 * next_q
    torch.testing.assert_close(meta["target_value"], target.squeeze(-1), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("learner", ["maddpg", "iddpg"])
def test_the_projected_target_bootstraps_from_the_layers_next_action(learner):
    """algo.target_projection: the TD target is r + gamma Q'(x', proj(pi'(x'))), the action the run
    executes at x' (computed here by hand with the target networks and the same layer), and only
    the target changes: the prediction, the actor loss and the loss's state_dict are those of the
    plain loss, and no hook is left on the actor."""
    from safe_torchrl.algorithms.iddpg import IDDPGLoss
    from safe_torchrl.algorithms.iddpg import make_critic as make_local_critic

    def build(target_projection=None):
        torch.manual_seed(0)
        actor = make_actor(N, OBS, ACT, [8])
        if learner == "maddpg":
            return make_loss(actor, make_critic(N, OBS, ACT, [16]), gamma=0.9, target_projection=target_projection)
        loss = IDDPGLoss(actor, make_local_critic(N, OBS, ACT, [16]), delay_actor=True, delay_value=True)
        loss.set_keys(state_action_value=STATE_ACTION_VALUE, reward=keys.REWARD, done=keys.DONE,
                      terminated=keys.TERMINATED)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
        loss.set_target_projection(target_projection)
        return loss

    layer = _projection(margin=2.0)
    layer.differentiable = False
    plain, projected = build(), build(layer)
    data = _batch()
    _, meta_plain = plain.loss_value(data.clone())
    _, meta = projected.loss_value(data.clone())
    with projected.target_actor_network_params.to_module(projected.actor_network):
        next_td = projected.actor_network(data.get("next").clone())
    raw_next = next_td.get(keys.ACTION).clone()
    layer(next_td)
    assert (next_td.get(keys.ACTION) - raw_next).abs().max() > 1e-3  # the rows move the next action
    with projected.target_value_network_params.to_module(projected.value_network):
        next_q = projected.value_network(next_td).get(STATE_ACTION_VALUE)
    target = data.get(("next", *keys.REWARD)) + 0.9 * next_q
    torch.testing.assert_close(meta["target_value"], target.squeeze(-1), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(meta["target_value"], meta_plain["target_value"])
    torch.testing.assert_close(meta["pred_value"], meta_plain["pred_value"])
    torch.testing.assert_close(projected.loss_actor(data.clone())[0], plain.loss_actor(data.clone())[0])
    assert not projected.actor_network._forward_hooks
    assert projected.state_dict().keys() == plain.state_dict().keys()


def _projection(margin=2.0):
    from safe_torchrl.constraints import CollisionAvoidance
    from safe_torchrl.safety.layer import SafetyLayer
    from safe_torchrl.safety.model import ConstraintModel

    torch.manual_seed(3)
    model = ConstraintModel(N * OBS, N * ACT, N * (N - 1), hidden=4)
    return SafetyLayer(model, CollisionAvoidance(N, margin), soft=True, rho=10.0, differentiable=True)


def test_differentiable_projection_reaches_the_actors_and_keeps_isolation():
    actor, critic = _parts()
    plain = make_loss(actor, critic, gamma=0.99)
    actor, critic = _parts()
    through = make_loss(actor, critic, gamma=0.99, action_projection=_projection())
    data = _batch()
    g_plain, g_through = _actor_grads(plain, data), _actor_grads(through, data)
    assert all(torch.isfinite(g).all() for g in g_through.values())
    assert any(not torch.allclose(g_plain[k], g_through[k]) for k in g_plain)  # the QP shapes the gradient
    _perturb_agent(through, 1)
    after = _actor_grads(through, data)
    for name in g_through:
        torch.testing.assert_close(g_through[name][0], after[name][0])



def test_iddpg_projection_keeps_each_actor_on_its_own_critic():
    """IDDPG through the differentiable layer: agent 0's gradient does not move when agent 1's
    actor changes (its own action is projected with the others' replay actions, as in MADDPG),
    and the projection still shapes it."""
    from safe_torchrl.algorithms.iddpg import IDDPGLoss
    from safe_torchrl.algorithms.iddpg import make_critic as make_local_critic

    def parts():
        torch.manual_seed(0)
        return make_actor(N, OBS, ACT, [8]), make_local_critic(N, OBS, ACT, [16])

    data = _batch()
    plain = IDDPGLoss(*parts(), delay_actor=True, delay_value=True)
    through = IDDPGLoss(*parts(), delay_actor=True, delay_value=True, action_projection=_projection())
    plain.set_keys(state_action_value=STATE_ACTION_VALUE)
    through.set_keys(state_action_value=STATE_ACTION_VALUE)
    g_plain, g_through = _actor_grads(plain, data), _actor_grads(through, data)
    assert any(not torch.allclose(g_plain[k], g_through[k]) for k in g_plain)  # the QP shapes the gradient
    _perturb_agent(through, 1)
    after = _actor_grads(through, data)
    for name in g_through:
        torch.testing.assert_close(g_through[name][0], after[name][0])

def test_time_out_bootstraps_and_termination_does_not():
    """On the real env, through the trainer's replay layout: a step that ends an episode at
    the horizon (truncated) bootstraps from Q'(x'); a step that reaches every goal does not."""
    from safe_torchrl.envs import make_env
    from safe_torchrl.algorithms.common import executed_transitions

    env = make_env(2, max_steps=1, seed=0)  # every first step is a time-out
    td = env.reset()
    for i, agent in enumerate(env.base_env._env.scenario.world.agents):  # env 0: every agent on its goal
        goal = torch.tensor([0.8 * i - 0.8, 0.0])  # goals far apart: no contact force moves anyone
        agent.goal.set_pos(goal, batch_index=0)
        agent.set_pos(goal, batch_index=0)
    td.set(keys.ACTION, torch.zeros(2, N, ACT))
    step = env.step(td)
    assert step.get(("next", "terminated")).squeeze(-1).tolist() == [True, False]
    assert step.get(("next", "truncated")).squeeze(-1).tolist() == [True, True]
    data = executed_transitions(step.unsqueeze(1))
    assert data.get(("next", *keys.TERMINATED)).squeeze(-1).tolist() == [[True] * N, [False] * N]

    actor, critic = _parts()
    loss = make_loss(actor, critic, gamma=0.9)
    _, meta = loss.loss_value(data)
    with loss.target_actor_network_params.to_module(loss.actor_network):
        next_td = loss.actor_network(data.get("next").clone())
    with loss.target_value_network_params.to_module(loss.value_network):
        next_q = loss.value_network(next_td).get(STATE_ACTION_VALUE).squeeze(-1)
    reward = data.get(("next", *keys.REWARD)).squeeze(-1)
    torch.testing.assert_close(meta["target_value"][0], reward[0])  # terminated: no bootstrap
    torch.testing.assert_close(meta["target_value"][1], reward[1] + 0.9 * next_q[1])  # time-out: bootstrap
    assert next_q[1].abs().min() > 1e-4  # the bootstrap term is really there
    env.close()


def test_set_keys_covers_the_action_key_too():
    """MADDPGLoss declares ``action`` among its accepted keys: with networks and data under
    another action key, ``set_keys(action=...)`` gives the same actor loss as the default."""
    from tensordict.nn import TensorDictModule

    actor, critic = _parts()
    default = make_loss(actor, critic, gamma=0.99)
    data = _batch()
    other = (keys.AGENTS, "joint_action")
    actor2 = TensorDictModule(actor.module, in_keys=[keys.OBSERVATION], out_keys=[other])
    critic2 = TensorDictModule(critic.module, in_keys=[keys.OBSERVATION, other], out_keys=[STATE_ACTION_VALUE])
    renamed = make_loss(actor2, critic2, gamma=0.99)
    renamed.set_keys(action=other)
    assert renamed.tensor_keys.action == other
    moved = data.clone()
    moved.set(other, moved.pop(keys.ACTION))
    torch.testing.assert_close(renamed.loss_actor(moved)[0], default.loss_actor(data)[0])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        renamed.set_keys(actions=other)
