"""SafetyLayer and SafetyTransform in real VmasEnv rollouts and a real TorchRL Collector."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from conftest import MARGIN, N_AGENTS, SOLVERS
from safe_torchrl import keys
from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.envs import make_env
from safe_torchrl.safety import project
from safe_torchrl.safety.layer import APPLIED_ACTION, SafetyLayer, SafetyTransform
from safe_torchrl.safety.model import ConstraintModel

K = N_AGENTS * (N_AGENTS - 1)
PAIRS = [(i, j) for i in range(N_AGENTS) for j in range(N_AGENTS) if i != j]


def make_actor(seed: int = 0) -> TensorDictModule:
    """A deterministic per-agent policy obs (10) -> action (2) in (-1, 1), strong enough to
    push the constraints."""
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(10, 2), nn.Tanh())
    with torch.no_grad():
        net[0].weight.mul_(4.0)
    return TensorDictModule(net, in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])


def known_g() -> torch.Tensor:
    g = torch.Generator().manual_seed(42)
    return 0.5 * torch.randn(K, 2 * N_AGENTS, generator=g)


def constant_model(g: torch.Tensor) -> ConstraintModel:
    """A constraint model whose sensitivity is the constant ``g`` [K, n] for every state."""
    model = ConstraintModel(10 * N_AGENTS, 2 * N_AGENTS, K, drift=False)
    with torch.no_grad():
        model.w2.zero_()
        model.b2.copy_(g)
    return model


def expected_G_h(observation: torch.Tensor, g: torch.Tensor, margin: float = MARGIN):
    """G and h of G a <= h for the constant model, computed from the positions directly:
    -d_ij + g_ij^T a <= -margin  <=>  g_ij^T a <= d_ij - margin."""
    pos = observation.reshape(-1, N_AGENTS, 10)[..., :2]
    d = torch.stack([torch.linalg.vector_norm(pos[:, i] - pos[:, j], dim=-1) for i, j in PAIRS], -1)
    return g.expand(pos.shape[0], K, 2 * N_AGENTS), d - margin


def flat(x: torch.Tensor) -> torch.Tensor:
    """[*B, N, 2] -> [prod(B), 2N]."""
    return x.reshape(-1, 2 * N_AGENTS)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("soft", [True, False])
def test_layer_in_a_rollout_equals_project(solver, soft, constraint):
    g = known_g()
    layer = SafetyLayer(constant_model(g), constraint, soft=soft, solver=solver)
    actor = make_actor()
    env = make_env(4, seed=0)
    rollout = env.rollout(12, TensorDictSequential(actor, layer))
    E, T = 4, 12
    safe, raw = rollout.get(keys.ACTION), rollout.get(keys.RAW_ACTION)
    obs = rollout.get(keys.OBSERVATION)
    assert safe.shape == raw.shape == (E, T, N_AGENTS, 2)
    assert rollout.get(keys.SLACK).shape == (E, T, K)
    assert rollout.get(keys.INFEASIBLE).shape == (E, T) and rollout.get(keys.INFEASIBLE).dtype == torch.bool
    assert rollout.get(keys.INTERVENTION).shape == (E, T)
    # the raw action is the actor's, untouched
    torch.testing.assert_close(raw, actor(rollout.select(keys.OBSERVATION).clone()).get(keys.ACTION))
    assert bool((safe.abs() <= 1).all())
    # the env executed the safe action
    torch.testing.assert_close(rollout.get(("next", *keys.EXECUTED_ACTION)), safe)
    # the safe action is project() of the raw action on G, h built from the positions
    G, h = expected_G_h(obs, g)
    ref = project(flat(raw), G, h, soft=soft, rho=500.0, low=-1.0, high=1.0, solver=solver)
    torch.testing.assert_close(flat(safe), ref.action, atol=1e-5, rtol=0)
    torch.testing.assert_close(rollout.get(keys.SLACK).reshape(-1, K), ref.slack, atol=1e-5, rtol=0)
    assert torch.equal(rollout.get(keys.INFEASIBLE).reshape(-1), ref.infeasible)
    intervention = torch.linalg.vector_norm(flat(safe) - flat(raw), dim=-1)
    torch.testing.assert_close(rollout.get(keys.INTERVENTION).reshape(-1), intervention, atol=1e-5, rtol=0)
    assert intervention.max() > 1e-2  # the layer really acted on this rollout
    env.close()


def test_soft_layer_intervenes_when_agents_start_close(fitted_model, constraint):
    model, _ = fitted_model
    layer = SafetyLayer(model, constraint, soft=True)
    env = make_env(48, init="unsafe", seed=5)
    td = make_actor(1)(env.reset())
    raw = flat(td.get(keys.ACTION)).clone()
    state = td.get(keys.OBSERVATION).reshape(48, -1)
    pos = td.get(keys.OBSERVATION)[..., :2]
    d = torch.stack([torch.linalg.vector_norm(pos[:, i] - pos[:, j], dim=-1) for i, j in PAIRS], -1)
    with torch.no_grad():
        g, _ = model(state)
    violated = (torch.einsum("bkn,bn->bk", g, raw) > d - MARGIN).any(-1)  # predicted next distance < margin
    assert (d.min(-1).values < MARGIN).any()  # unsafe init put some agents close
    assert violated.any() and not violated.all()
    out = layer(td)
    intervention = out.get(keys.INTERVENTION)
    assert bool((intervention[violated] > 1e-4).all())
    assert bool((intervention[~violated] < 1e-4).all())  # a safe action is left alone
    safe = flat(out.get(keys.ACTION))
    slack = out.get(keys.SLACK)
    # the soft constraint holds with its slack, and slack is used only where the box forces it
    assert bool((torch.einsum("bkn,bn->bk", g, safe) <= d - MARGIN + slack + 1e-4).all())
    assert not out.get(keys.INFEASIBLE).any()
    env.close()


@pytest.mark.parametrize("solver", SOLVERS)
def test_transform_records_the_executed_action(solver, constraint):
    g = known_g()
    layer = SafetyLayer(constant_model(g), constraint, soft=True, solver=solver)
    env = make_env(4, seed=1).append_transform(SafetyTransform(layer))
    check_env_specs(env)
    actor = make_actor()
    rollout = env.rollout(10, actor)
    applied = rollout.get(("next", *APPLIED_ACTION))
    executed = rollout.get(("next", *keys.EXECUTED_ACTION))
    torch.testing.assert_close(applied, executed)
    policy_action = rollout.get(keys.ACTION)  # what the policy wrote: kept as the policy's action
    torch.testing.assert_close(policy_action, actor(rollout.select(keys.OBSERVATION).clone()).get(keys.ACTION))
    G, h = expected_G_h(rollout.get(keys.OBSERVATION), g)
    ref = project(flat(policy_action), G, h, soft=True, rho=500.0, low=-1.0, high=1.0, solver=solver)
    torch.testing.assert_close(flat(applied), ref.action, atol=1e-5, rtol=0)
    torch.testing.assert_close(rollout.get(("next", *keys.SLACK)).reshape(-1, K), ref.slack, atol=1e-5, rtol=0)
    assert rollout.get(("next", *keys.INTERVENTION)).max() > 1e-2
    assert rollout.get(("next", *keys.INFEASIBLE)).shape == (4, 10)
    env.close()


def _one_batch(env, policy, frames: int):
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()


def test_collector_with_the_module_stores_the_applied_action(constraint):
    g = known_g()
    layer = SafetyLayer(constant_model(g), constraint, soft=True)
    env = make_env(4, seed=2)
    batch = _one_batch(env, TensorDictSequential(make_actor(), layer), frames=32)
    assert batch.batch_size == (4, 8)
    stored = batch.get(keys.ACTION)
    torch.testing.assert_close(stored, batch.get(("next", *keys.EXECUTED_ACTION)))  # stored = applied
    raw = batch.get(keys.RAW_ACTION)
    G, h = expected_G_h(batch.get(keys.OBSERVATION), g)
    ref = project(flat(raw), G, h, soft=True, rho=500.0, low=-1.0, high=1.0)
    torch.testing.assert_close(flat(stored), ref.action, atol=1e-5, rtol=0)
    assert (stored - raw).abs().max() > 1e-2
    assert batch.get(keys.SLACK).shape == (4, 8, K)


def test_collector_with_the_transform_stores_the_applied_action(constraint):
    g = known_g()
    layer = SafetyLayer(constant_model(g), constraint, soft=True)
    env = make_env(4, seed=3).append_transform(SafetyTransform(layer))
    batch = _one_batch(env, make_actor(), frames=32)
    assert batch.batch_size == (4, 8)
    applied = batch.get(("next", *APPLIED_ACTION))
    torch.testing.assert_close(applied, batch.get(("next", *keys.EXECUTED_ACTION)))
    G, h = expected_G_h(batch.get(keys.OBSERVATION), g)
    ref = project(flat(batch.get(keys.ACTION)), G, h, soft=True, rho=500.0, low=-1.0, high=1.0)
    torch.testing.assert_close(flat(applied), ref.action, atol=1e-5, rtol=0)
    assert (applied - batch.get(keys.ACTION)).abs().max() > 1e-2


@pytest.mark.parametrize("rho", [0.0, -5.0])
def test_bad_rho_names_the_value(rho, constraint):
    with pytest.raises(ValueError, match=rf"rho={rho}"):
        SafetyLayer(constant_model(known_g()), constraint, rho=rho)


def test_bad_solver_and_mismatch(constraint):
    with pytest.raises(ValueError, match="'osqp'"):
        SafetyLayer(constant_model(known_g()), constraint, solver="osqp")
    with pytest.raises(ValueError, match="12"):
        SafetyLayer(constant_model(known_g()), CollisionAvoidance(4, MARGIN))


def test_decay_one_is_the_papers_rows_and_smaller_decay_scales_the_gap():
    """h = decay * (C - c(x)) - drift: decay 1 gives the paper's rows bit for bit; at the margin
    (c = C) every decay gives -drift; inside it (d < m) the row asks for a recovery of
    decay * (m - d), not all of it."""
    from safe_torchrl.safety.model import ConstraintModel

    torch.manual_seed(0)
    model = ConstraintModel(6, 6, 6, drift=True)
    state = torch.randn(5, 6)
    margin = 0.33
    distance = torch.tensor([0.5, 0.33, 0.2, 0.1, 0.33])[:, None].expand(5, 6)
    signal, bound = -distance, -margin
    g1, h1 = model.linearized_constraints(state, signal, bound)
    _, drift = model(state)
    assert torch.equal(h1, bound - signal - drift)
    assert torch.equal(model.linearized_constraints(state, signal, bound, 1.0)[1], h1)
    for decay in (0.1, 0.3, 0.5):
        g, h = model.linearized_constraints(state, signal, bound, decay)
        assert torch.equal(g, g1)
        torch.testing.assert_close(h, decay * (distance - margin) - drift)
        torch.testing.assert_close(h[1], -drift[1])  # at the margin: hold the gap, whatever the decay
        assert (h[2:4] + drift[2:4] < 0).all()  # inside: a recovery is asked for ...
        assert (h[2:4] + drift[2:4] > (distance - margin)[2:4]).all()  # ... smaller than the whole excess


def test_layer_refuses_a_decay_outside_0_1(fitted_model, constraint):
    model, _ = fitted_model
    for decay in (0.0, 1.5):
        with pytest.raises(ValueError, match=f"decay={decay}"):
            SafetyLayer(model, constraint, decay=decay)


def test_layer_projects_onto_the_decayed_rows(fitted_model, constraint):
    from tensordict import TensorDict

    from safe_torchrl.safety import project

    model, _ = fitted_model
    torch.manual_seed(1)
    obs = torch.randn(8, N_AGENTS, 10) * 0.3
    raw = torch.rand(8, N_AGENTS, 2) * 2 - 1
    layer = SafetyLayer(model, constraint, soft=False, decay=0.3)
    out = layer(TensorDict({keys.OBSERVATION: obs, keys.ACTION: raw}, [8]))
    state = obs.reshape(8, -1)
    G, h = model.linearized_constraints(state, constraint.signal(obs), constraint.bound, 0.3)
    ref = project(raw.reshape(8, -1), G, h, soft=False, low=-1.0, high=1.0)
    torch.testing.assert_close(out.get(keys.ACTION).reshape(8, -1), ref.action)


def test_robust_rows_hold_the_nominal_rows_for_every_disturbance_in_the_box(fitted_model, constraint):
    """With ``disturbance=d`` the hard projection's answer a satisfies the nominal rows
    G (a + w) <= h for every w with |w|_inf <= d (checked at every corner of the box, where
    the worst case of a linear row lies); without it some corner breaks a row."""
    import itertools

    from tensordict import TensorDict

    model, _ = fitted_model
    torch.manual_seed(2)
    obs = torch.randn(64, N_AGENTS, 10) * 0.3
    raw = torch.rand(64, N_AGENTS, 2) * 2 - 1
    d = 0.2
    G, h = model.linearized_constraints(obs.reshape(64, -1), constraint.signal(obs), constraint.bound, 0.5)
    _, h_robust = model.linearized_constraints(obs.reshape(64, -1), constraint.signal(obs), constraint.bound,
                                               0.5, d)
    torch.testing.assert_close(h - h_robust, d * G.abs().sum(-1))
    corners = d * torch.tensor(list(itertools.product((-1.0, 1.0), repeat=2 * N_AGENTS)))  # [64, n]

    def worst_violation(disturbance):
        layer = SafetyLayer(model, constraint, soft=False, decay=0.5, disturbance=disturbance)
        out = layer(TensorDict({keys.OBSERVATION: obs, keys.ACTION: raw}, [64]))
        a = out.get(keys.ACTION).reshape(64, 1, -1) + corners  # [64, corners, n]
        rows = torch.einsum("bkn,bcn->bck", G, a) - h[:, None]
        return rows[~out.get(keys.INFEASIBLE)].amax(), (~out.get(keys.INFEASIBLE)).sum()

    robust, feasible = worst_violation(d)
    assert feasible >= 32 and robust <= 1e-5
    nominal, _ = worst_violation(0.0)
    assert nominal > 1e-3


def test_layer_refuses_a_bad_disturbance_bound(fitted_model, constraint):
    model, _ = fitted_model
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="disturbance=(-0.1|nan)"):
            SafetyLayer(model, constraint, disturbance=bad)


def test_error_margin_keeps_that_much_distance_in_reserve(fitted_model, constraint):
    """error_margin e lowers h by the reserve clamp(gap, 0, e): by e once the gap to the margin
    exceeds e, by the gap below that, not at all at or inside the margin; the projected
    action's rows then hold with that reserve to spare (hard, feasible instances)."""
    from tensordict import TensorDict

    model, _ = fitted_model
    torch.manual_seed(3)
    obs = torch.randn(32, N_AGENTS, 10) * 0.3
    raw = torch.rand(32, N_AGENTS, 2) * 2 - 1
    state, signal = obs.reshape(32, -1), constraint.signal(obs)
    G, h = model.linearized_constraints(state, signal, constraint.bound, 0.5)
    _, h_reserve = model.linearized_constraints(state, signal, constraint.bound, 0.5, 0.0, 0.02)
    gap = -signal - MARGIN  # distance - margin
    expected = torch.where(gap >= 0.02, 0.02, torch.where(gap <= 0, 0.0, gap))
    assert (gap > 0.02).any() and (gap < 0).any() and ((gap > 0) & (gap < 0.02)).any()
    torch.testing.assert_close(h - h_reserve, expected)
    out = SafetyLayer(model, constraint, soft=False, decay=0.5, error_margin=0.02)(
        TensorDict({keys.OBSERVATION: obs, keys.ACTION: raw}, [32]))
    feasible = ~out.get(keys.INFEASIBLE)
    rows = torch.einsum("bkn,bn->bk", G, out.get(keys.ACTION).reshape(32, -1)) - h
    assert feasible.sum() >= 16 and (rows[feasible] <= -expected[feasible] + 1e-6).all()
    for bad in (-0.01, float("inf")):
        with pytest.raises(ValueError, match="error_margin="):
            SafetyLayer(model, constraint, error_margin=bad)


def test_a_layer_for_another_team_size_is_refused_naming_both_numbers(fitted_model):
    """A 3-agent model on a 5-agent env: refused when the transform is appended, and by the
    layer as a policy module at its first call, with both sizes in the message."""
    from tensordict import TensorDict

    model, _ = fitted_model
    layer = SafetyLayer(model, CollisionAvoidance(N_AGENTS, MARGIN))
    with pytest.raises(ValueError, match=r"5 agents with observations of size 14 .*joint state of 30"):
        make_env(2, n_agents=5, max_steps=5).append_transform(SafetyTransform(layer))
    data = TensorDict({keys.OBSERVATION: torch.zeros(2, 5, 14), keys.ACTION: torch.zeros(2, 5, 2)}, [2])
    with pytest.raises(ValueError, match=r"joint state 70, joint action 10\); the constraint model was fitted"):
        layer(data)


def test_store_applied_action_puts_the_executed_action_in_the_replay_buffer(fitted_model):
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from safe_torchrl.safety.layer import StoreAppliedAction

    model, _ = fitted_model
    layer = SafetyLayer(model, CollisionAvoidance(N_AGENTS, MARGIN), soft=True)
    env = make_env(8, init="unsafe", max_steps=10, seed=0).append_transform(SafetyTransform(layer))
    torch.manual_seed(0)
    data = env.rollout(10, make_actor()).reshape(-1)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100), transform=StoreAppliedAction())
    buffer.extend(data)
    stored = buffer[:]
    applied = data.get(("next", *APPLIED_ACTION))
    assert torch.equal(stored.get(keys.ACTION), applied)
    assert not torch.equal(data.get(keys.ACTION), applied)  # the layer did change some actions


def test_the_transform_takes_the_box_from_the_env_unless_given(fitted_model):
    from torchrl.envs import TransformedEnv
    from torchrl.envs.libs.vmas import VmasEnv

    model, _ = fitted_model
    constraint = CollisionAvoidance(N_AGENTS, MARGIN)
    from safe_torchrl.envs.navigation import SafeNavigation

    # a control range of 0.5: the transform's layer projects onto [-0.5, 0.5]
    env = TransformedEnv(VmasEnv(SafeNavigation(), num_envs=2, n_agents=N_AGENTS, continuous_actions=True,
                                 u_range=0.5))
    obs = env.observation_spec[keys.OBSERVATION].shape[-1]
    layer = SafetyLayer(ConstraintModel(N_AGENTS * obs, 2 * N_AGENTS, K), constraint)
    env.append_transform(SafetyTransform(layer))
    assert (layer.low, layer.high) == (-0.5, 0.5)
    given = SafetyLayer(model, constraint, low=-0.3, high=0.3)
    make_env(2, max_steps=5).append_transform(SafetyTransform(given))
    assert (given.low, given.high) == (-0.3, 0.3)
    default = SafetyLayer(model, constraint)
    assert (default.low, default.high) == (-1.0, 1.0)


def test_neighbour_rows_are_the_full_rows_of_the_selected_pairs_and_padding_is_inert():
    """A per-pair model with 5 agents' 2-nearest rows (unordered, padded): each active row is the
    full model's row of its pair, padding rows are 0 <= 1, and the projection equals the one onto
    the active rows alone."""
    torch.manual_seed(0)
    n = 5
    model = ConstraintModel(4 * n, 2 * n, n * (n - 1), drift=True)
    full = SafetyLayer(model, CollisionAvoidance(n, MARGIN), soft=True, decay=0.5)
    near = SafetyLayer(model, CollisionAvoidance(n, MARGIN, neighbours_k=2, unordered=True), soft=True, decay=0.5)
    obs = torch.cat([0.6 * torch.randn(6, n, 2), 0.2 * torch.randn(6, n, 2)], -1)
    G_full, h_full = full.linearized_constraints(obs)
    G, h = near.linearized_constraints(obs)
    rows = near.constraint.rows(obs)
    assert G.shape == (6, 10, 2 * n) and (~rows.active).any()  # some envs need fewer than 10 rows
    for b in range(6):
        on = rows.active[b]
        torch.testing.assert_close(G[b, on], G_full[b, rows.index[b, on]])
        torch.testing.assert_close(h[b, on], h_full[b, rows.index[b, on]])
        assert (G[b, ~on] == 0).all() and (h[b, ~on] == 1).all()
    action = torch.rand(6, 2 * n, dtype=torch.float64) * 2 - 1
    out = project(action, G.double(), h.double(), soft=True, low=-1.0, high=1.0)
    for b in range(6):
        on = rows.active[b]
        alone = project(action[b:b + 1], G[b:b + 1, on].double(), h[b:b + 1, on].double(), soft=True, low=-1.0,
                        high=1.0)
        torch.testing.assert_close(out.action[b:b + 1], alone.action, atol=1e-9, rtol=0)


def test_the_layer_counts_each_projection_outcome(fitted_model):
    model, _ = fitted_model
    layer = SafetyLayer(model, CollisionAvoidance(N_AGENTS, MARGIN), soft=False)
    env = make_env(6, init="unsafe", max_steps=10, seed=0).append_transform(SafetyTransform(layer))
    layer.pop_status_counts()  # whatever building the env projected
    data = env.rollout(10)
    counts = layer.pop_status_counts()
    assert sum(counts.values()) == 60 and set(counts) == {"solved", "infeasible", "not_finite", "approximate",
                                                          "unsolved"}
    assert counts["infeasible"] == int(data["next", *keys.INFEASIBLE].sum())
    assert sum(layer.pop_status_counts().values()) == 0  # popped: counting starts again


def _warm_cuda_layer(soft: bool):
    """A layer on CUDA and a batch of 256 it has already been called on once (caches warm)."""
    from tensordict import TensorDict

    constraint = CollisionAvoidance(N_AGENTS, MARGIN)
    model = ConstraintModel(N_AGENTS * 10, N_AGENTS * 2, N_AGENTS * (N_AGENTS - 1), drift=True).to("cuda")
    layer = SafetyLayer(model, constraint, soft=soft)
    gen = torch.Generator(device="cuda").manual_seed(0)
    td = TensorDict({keys.OBSERVATION: torch.randn(256, N_AGENTS, 10, device="cuda", generator=gen),
                     keys.ACTION: torch.rand(256, N_AGENTS, 2, device="cuda", generator=gen) * 2 - 1}, [256])
    layer(td.clone())
    torch.cuda.synchronize()
    return layer, td


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("soft", [False, True])
def test_layer_step_on_cuda_never_synchronizes_with_the_host(soft):
    """By default (``no_sync_exit_reads=False``) the layer's step on CUDA (rows, model, projection,
    status counts) makes no host-device sync: under ``set_sync_debug_mode("error")`` any sync raises."""
    layer, td = _warm_cuda_layer(soft)
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = layer(td.clone())
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert out[keys.ACTION].device.type == "cuda"
    assert sum(layer.pop_status_counts().values()) == 2 * 256


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("soft", [False, True])
def test_layer_step_on_cuda_reads_the_host_at_most_once_a_stage(soft, monkeypatch):
    """With ``no_sync_exit_reads`` the step reads on the host only whether every instance has
    finished, after the few-row stage and at each checkpoint but the last."""
    import dataclasses
    import warnings

    from safe_torchrl.safety.solvers import batched

    monkeypatch.setattr(batched, "OPTIONS", dataclasses.replace(batched.OPTIONS, no_sync_exit_reads=True))
    layer, td = _warm_cuda_layer(soft)
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            layer(td.clone())
    finally:
        torch.cuda.set_sync_debug_mode("default")
    syncs = [w for w in caught if "synchroniz" in str(w.message)]
    assert len(syncs) <= len(batched.OPTIONS.checkpoints_no_sync[int(soft)]), [str(w.message) for w in syncs]


def test_set_keys_renames_what_the_layer_reads_and_writes(constraint):
    """TorchRL's convention: set_keys moves the layer onto another group's keys."""
    from tensordict import TensorDict

    torch.manual_seed(0)
    layer = SafetyLayer(ConstraintModel(30, 6, 6), constraint).set_keys(
        observation=("team", "obs"), action=("team", "act"), raw_action=("team", "raw"))
    assert layer.in_keys == [("team", "obs"), ("team", "act")] and ("team", "raw") in layer.out_keys
    td = TensorDict({("team", "obs"): torch.randn(4, 3, 10), ("team", "act"): torch.rand(4, 3, 2) * 2 - 1}, [4])
    out = layer(td)
    assert out.get(("team", "act")).shape == (4, 3, 2) and ("team", "raw") in out.keys(True)
    with pytest.raises(ValueError, match="unknown key name"):
        layer.set_keys(actions=("x",))


def test_a_layer_without_the_action_box_clips_the_unboxed_projection():
    """action_box=False (the authors' soft QP): the soft QP without a box (cvxpy), then the clip."""
    import cvxpy as cp
    from tensordict import TensorDict

    g, margin = known_g(), MARGIN + 0.6  # a wide margin: rows the raw actions break, some only beyond the box
    unboxed = SafetyLayer(constant_model(g), CollisionAvoidance(N_AGENTS, margin), soft=True, rho=1000.0,
                          action_box=False)
    boxed = SafetyLayer(constant_model(g), CollisionAvoidance(N_AGENTS, margin), soft=True, rho=1000.0)
    obs = make_env(16, seed=3).reset().get(keys.OBSERVATION)
    raw = torch.sign(torch.randn(16, N_AGENTS, 2, generator=torch.Generator().manual_seed(0))) * 0.95
    td = TensorDict({keys.OBSERVATION: obs, keys.ACTION: raw}, batch_size=[16])
    safe = flat(unboxed(td.clone()).get(keys.ACTION)).double()
    G, h = expected_G_h(obs, g, margin)
    free = []
    for b in range(16):
        a, eps = cp.Variable(2 * N_AGENTS), cp.Variable(K, nonneg=True)
        goal = 0.5 * cp.sum_squares(a - flat(raw)[b].double().numpy()) + 1000.0 * cp.sum(eps)
        cp.Problem(cp.Minimize(goal), [G[b].double().numpy() @ a <= h[b].double().numpy() + eps]).solve(
            solver=cp.CLARABEL)
        free.append(torch.as_tensor(a.value))
    free = torch.stack(free)
    torch.testing.assert_close(safe, free.clamp(-1, 1), atol=1e-4, rtol=0)
    beyond = (free.abs() > 1 + 1e-3).any(1)
    assert beyond.any()  # the unboxed answer leaves the box on some instance ...
    with_box = flat(boxed(td.clone()).get(keys.ACTION)).double()
    assert not torch.allclose(safe[beyond], with_box[beyond], atol=1e-3)  # ... where the box changes the answer


@pytest.mark.parametrize("soft", [False, True])
def test_with_an_action_disc_the_layer_solves_the_qp_over_the_inscribed_octagon(soft):
    """The answer of a layer told that the env clamps actions to a disc is cvxpy's over that
    disc's inscribed regular octagon (built here from its 8 vertices on the circle), and lies in
    the disc, where the env's clamp leaves it as the QP chose it."""
    import cvxpy as cp

    g = known_g()
    layer = SafetyLayer(constant_model(g), CollisionAvoidance(N_AGENTS, MARGIN), soft=soft, rho=50.0,
                        on_infeasible="least_violation", action_norm=1.0)
    env = make_env(6, max_steps=5, seed=3, init="unsafe")
    td = env.reset()
    raw = torch.randn(6, N_AGENTS, 2, generator=torch.Generator().manual_seed(1)) * 2
    td.set(keys.ACTION, raw.clamp(-1, 1))
    out = layer(td.clone())
    safe = out[keys.ACTION]
    assert (torch.linalg.vector_norm(safe, dim=-1) <= 1 + 1e-6).all()
    assert (torch.linalg.vector_norm(raw.clamp(-1, 1), dim=-1) > 1.2).any()  # some raw actions leave the disc
    assert out[keys.SLACK].shape[-1] == K  # the octagon's rows are not constraint rows
    G, h = expected_G_h(td[keys.OBSERVATION], g)
    angles = torch.pi / 8 + torch.arange(8) * torch.pi / 4
    vertices = torch.stack([angles.cos(), angles.sin()], -1).double()  # on the unit circle
    edges = [(vertices[k], vertices[(k + 1) % 8]) for k in range(8)]
    compared = 0
    for b in range(6):
        a, s = cp.Variable(2 * N_AGENTS), cp.Variable(K, nonneg=True)
        rows = [G[b].double().numpy() @ a <= h[b].double().numpy() + (s if soft else 0)]
        for i in range(N_AGENTS):  # each edge's outward normal: the vertex pair's midpoint direction
            for p, q in edges:
                n = ((p + q) / 2).numpy()
                rows.append(n @ a[2 * i:2 * i + 2] <= float(n @ p.numpy()))
        target = raw[b].clamp(-1, 1).reshape(-1).double().numpy()
        objective = 0.5 * cp.sum_squares(a - target) + (50.0 * cp.sum(s) if soft else 0)
        problem = cp.Problem(cp.Minimize(objective), rows)
        problem.solve(solver=cp.CLARABEL)
        if problem.status != "optimal":
            assert not soft and bool(out[keys.INFEASIBLE][b])
            continue
        compared += 1
        torch.testing.assert_close(safe[b].reshape(-1).double(), torch.from_numpy(a.value), atol=2e-4, rtol=0)
    assert compared >= 3


def test_a_bad_action_norm_is_refused_by_value():
    with pytest.raises(ValueError, match="action_norm=-1.0"):
        SafetyLayer(constant_model(known_g()), CollisionAvoidance(N_AGENTS, MARGIN), action_norm=-1.0)
