"""The pairwise constraint model: its symmetries, its fit on real VMAS data, and its transfer to other team sizes."""
from __future__ import annotations

import math

import pytest
import torch

from safe_torchrl.constraints import CollisionAvoidance, ordered_pairs
from safe_torchrl.envs import make_env
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import evaluate, fit_constraint_model
from safe_torchrl.safety.layer import SafetyLayer, SafetyTransform
from safe_torchrl.safety.pairwise import PairwiseConstraintModel
from safe_torchrl.safety.store import load_constraint_model, save_constraint_model


def _observations(n: int, batch: int = 5, seed: int = 0) -> torch.Tensor:
    """Per-agent observations [B, N, 4]: position (spread over [-1, 1]) and velocity (|v| <= 0.2)."""
    g = torch.Generator().manual_seed(seed)
    pos = 2 * torch.rand(batch, n, 2, generator=g) - 1
    vel = 0.2 * (2 * torch.rand(batch, n, 2, generator=g) - 1)
    return torch.cat([pos, vel], -1)


def _model(seed: int = 0) -> PairwiseConstraintModel:
    torch.manual_seed(seed)
    model = PairwiseConstraintModel(hidden=16)
    for p in model.net.parameters():  # larger weights than the default init: every output matters
        p.data.normal_(0, 1)
    return model


def test_the_two_orders_of_a_pair_get_the_same_row():
    model, obs = _model(), _observations(4)
    g, drift = model.sensitivities(obs)
    i, j = ordered_pairs(4)
    row = {(a, b): k for k, (a, b) in enumerate(zip(i.tolist(), j.tolist()))}
    for (a, b), k in row.items():
        torch.testing.assert_close(g[:, k], g[:, row[(b, a)]])
        torch.testing.assert_close(drift[:, k], drift[:, row[(b, a)]])
    # a row only touches its own two agents' actions
    touched = g.reshape(*g.shape[:2], 4, 2).abs().sum(-1) > 0
    for (a, b), k in row.items():
        assert touched[:, k, a].all() and touched[:, k, b].all() and touched[:, k].sum(-1).eq(2).all()


def test_permuting_the_agents_permutes_the_rows():
    model, obs = _model(), _observations(5)
    perm = torch.tensor([3, 0, 4, 1, 2])  # new agent q is old agent perm[q]
    g, drift = model.sensitivities(obs)
    g_p, drift_p = model.sensitivities(obs[:, perm])
    i, j = ordered_pairs(5)
    old_row = {(a, b): k for k, (a, b) in enumerate(zip(i.tolist(), j.tolist()))}
    g, g_p = g.reshape(5, -1, 5, 2), g_p.reshape(5, -1, 5, 2)
    for k, (a, b) in enumerate(zip(i.tolist(), j.tolist())):
        k_old = old_row[(perm[a].item(), perm[b].item())]
        torch.testing.assert_close(drift_p[:, k], drift[:, k_old])
        torch.testing.assert_close(g_p[:, k], g[:, k_old][:, perm])


def test_rotating_and_translating_the_scene_rotates_the_sensitivities():
    model, obs = _model(), _observations(3).double()
    model = model.double()
    angle = 0.7
    R = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
    moved = torch.cat([obs[..., :2] @ R.T + torch.tensor([0.3, -1.1], dtype=torch.float64), obs[..., 2:4] @ R.T], -1)
    g, drift = model.sensitivities(obs)
    g_m, drift_m = model.sensitivities(moved)
    torch.testing.assert_close(drift_m, drift)
    torch.testing.assert_close(g_m.reshape(*g.shape[:2], 3, 2), g.reshape(*g.shape[:2], 3, 2) @ R.T)


def test_far_pairs_read_as_pairs_at_the_distance_cap():
    model = _model()
    near, far = torch.zeros(1, 2, 4), torch.zeros(1, 2, 4)
    near[0, 1, 0], far[0, 1, 0] = 1.5, 6.0  # both beyond the cap (1.0), same velocities (0)
    for obs in (near, far):
        obs[0, 0, 2:] = torch.tensor([0.1, -0.05])
    torch.testing.assert_close(model.sensitivities(near), model.sensitivities(far))


def test_predict_equals_the_dense_rows():
    model, obs = _model(), _observations(4)
    action = torch.randn(obs.shape[0], 8)
    signal = CollisionAvoidance(4).signal(obs)
    g, drift = model.sensitivities(obs)
    torch.testing.assert_close(model.predict(obs, signal, action),
                               signal + drift + torch.einsum("bkn,bn->bk", g, action))


@pytest.fixture(scope="module")
def fitted_on_three():
    env = make_env(50, n_agents=3, max_steps=60, seed=0)
    data = collect_random_transitions(env, 200, 59)
    model, report = fit_constraint_model(data, CollisionAvoidance(3, 0.33), kind="pairwise", hidden=32,
                                         drift=True, epochs=4, seed=0, progress=False)
    return model, report


def test_a_model_fitted_on_three_agents_predicts_as_well_at_eight(fitted_on_three, tmp_path):
    """Fitted on 3 agents' random-policy data, its error on 8 agents' data (their own arena) is close
    to its error on 3, and far below the naive c(x') = c(x)."""
    model, report = fitted_on_three
    assert report.val_within_tol > 2 * report.hold_within_tol
    env = make_env(20, n_agents=8, max_steps=40, seed=1)
    data8 = collect_random_transitions(env, 20, 39)
    mse, within, hold = evaluate(model, data8, CollisionAvoidance(8, 0.33))
    assert mse.mean().item() < 1.5 * report.val_mse
    assert within > 2 * hold
    # saved and loaded, it is the same model
    save_constraint_model(tmp_path / "m.pt", model, {"fit": "test"}, report)
    loaded, _, _ = load_constraint_model(tmp_path / "m.pt")
    obs = data8.agent_view(data8.state[:7])
    torch.testing.assert_close(loaded.sensitivities(obs), model.sensitivities(obs))


def test_the_layer_enforces_a_three_agent_model_on_six_agents_with_neighbour_rows(fitted_on_three):
    from torchrl.envs.utils import check_env_specs

    model, _ = fitted_on_three
    constraint = CollisionAvoidance(6, 0.33, agent_radius=0.15, neighbours_k=2, unordered=True)
    layer = SafetyLayer(model, constraint, soft=True, decay=0.5)
    env = make_env(8, n_agents=6, init="unsafe", max_steps=20, seed=2).append_transform(SafetyTransform(layer))
    check_env_specs(env)
    data = env.rollout(20)
    assert data["next", "safety", "slack"].shape == (8, 20, constraint.num_constraints) == (8, 20, 12)


def test_a_pairwise_model_refuses_data_without_a_team():
    layer = SafetyLayer(_model(), CollisionAvoidance(3, 0.33))
    with pytest.raises(ValueError, match="pairwise model needs"):
        layer.check_shapes((4, 3, 10), (4, 3, 3))  # actions of size 3
    with pytest.raises(ValueError, match="no pairs"):
        from safe_torchrl.safety.data import Transitions

        class Arena:
            num_constraints, bound = 2, 1.0

            def signal(self, observation):
                return observation[..., 0]

        data = Transitions(torch.zeros(4, 6), torch.zeros(4, 4), torch.zeros(4, 6), 2)
        fit_constraint_model(data, Arena(), kind="pairwise", epochs=1, progress=False)
