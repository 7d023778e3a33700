"""Where we say "the paper's", the paper's algorithm; where we count, exact counts.

The noise order of Algorithm 1, the penalty's scale, exactly ``test_episodes`` test episodes,
per-agent gradient clipping, and what an infeasible hard QP executes.
"""
import cvxpy as cp
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from safe_torchrl import keys
from safe_torchrl.algorithms.common import clip_grad_norm_per_agent, make_actor
from safe_torchrl.metrics import collected_steps, first_episode_mask
from safe_torchrl.safety.layer import SafetyLayer
from safe_torchrl.safety.projection import LEAST_VIOLATION_RHO, Status, project
from safe_torchrl.trainer import Trainer, evaluation_metrics
from test_train import _cfg


# -- noise order ---------------------------------------------------------------------------------

def test_the_paper_presets_add_the_noise_before_the_layer_as_the_authors_code_does():
    """The authors' final scripts project the noisy action (docs/PAPER.md); Algorithm 1's text
    (noise after the layer) stays a setting."""
    for group in ("paper_hard", "paper_soft", "hard", "soft", "none"):
        assert _cfg(f"safety={group}").algo.noise.value == "before_layer", group
    assert _cfg("safety=paper_soft", "algo.noise=after_layer").algo.noise.value == "after_layer"


def test_only_the_paper_soft_preset_drops_the_action_box():
    assert _cfg("safety=paper_soft").safety.action_box is False
    for group in ("paper_hard", "hard", "soft"):
        assert _cfg(f"safety={group}").safety.action_box is True, group


@pytest.mark.parametrize("noise", ["before_layer", "after_layer"])
def test_the_layer_sees_the_noisy_action_only_when_the_noise_goes_first(noise, tmp_path, caplog):
    with caplog.at_level("WARNING"):
        trainer = Trainer(_cfg("safety=soft", f"algo.noise={noise}", cache=tmp_path / "cache"), tmp_path / "run")
    assert ("noise is added to the safe action" in caplog.text) == (noise == "after_layer")
    td = trainer.env.reset()
    out = trainer.policy(td.clone())
    actor_action = trainer.actor(td.clone()).get(keys.ACTION)
    raw = out.get(keys.RAW_ACTION)  # what the layer was given
    noise_value = out.get(keys.EXPLORATION_NOISE)
    if noise == "after_layer":  # Algorithm 1: project pi(x), then add the noise to the safe action
        torch.testing.assert_close(raw, actor_action)
        layer = next(m for m in trainer.policy.module if isinstance(m, SafetyLayer))
        safe = layer(td.clone().set(keys.ACTION, actor_action)).get(keys.ACTION)
        torch.testing.assert_close(out.get(keys.ACTION), (safe + noise_value).clamp(-1, 1))
    else:  # ours: the layer filters the noise too
        torch.testing.assert_close(raw, (actor_action + noise_value).clamp(-1, 1))


# -- the penalty's scale -------------------------------------------------------------------------

def test_rho_weighs_the_slack_against_half_the_squared_distance():
    """min 1/2 (a - 1)^2 + rho * eps s.t. a <= eps: a = 1 - rho for rho < 1 (the form of the authors'
    code and of qpsolvers/OSQP; ||a - 1||^2 + rho * eps would give 1 - rho / 2)."""
    a0, G, h = torch.tensor([[1.0]]), torch.tensor([[[1.0]]]), torch.tensor([[0.0]])
    for rho in (0.1, 0.25, 0.6):
        out = project(a0.double(), G.double(), h.double(), soft=True, rho=rho, low=-2.0, high=2.0)
        assert out.action.item() == pytest.approx(1 - rho, abs=1e-9)
        assert out.slack.item() == pytest.approx(1 - rho, abs=1e-9)


def test_the_paper_soft_preset_has_the_authors_rho_and_ours_keeps_its_value():
    assert _cfg("safety=paper_soft").safety.rho == 1000.0  # the authors' code: 1/2 ||.||^2 + 1000 ||eps||_1
    assert _cfg("safety=soft").safety.rho == 500.0  # the same problem our rows always solved (1000 in ||.||^2 form)


# -- exactly test_episodes episodes ----------------------------------------------------------------

def _rollout(done_at: list[list[int]], steps: int, n_agents: int = 3) -> TensorDict:
    """A test rollout [E, T] with the env's real keys: env e is done at the steps in done_at[e]
    (and restarts after each); reward 1 per step; agents far apart (no collision)."""
    E = len(done_at)
    done = torch.zeros(E, steps, 1, dtype=torch.bool)
    for e, ts in enumerate(done_at):
        done[e, ts] = True
    obs = torch.zeros(E, steps, n_agents, 18)
    obs[..., 0] = torch.arange(n_agents, dtype=torch.float32) * 2.0  # 2 apart: no pair overlaps
    state = obs[..., :4]  # the world's positions and velocities (WorldState's ("agents", "state"))
    return TensorDict({
        keys.OBSERVATION: obs, keys.AGENT_STATE: state.clone(),
        "next": TensorDict({keys.OBSERVATION: obs.clone(), keys.AGENT_STATE: state.clone(),
                            keys.REWARD: torch.ones(E, steps, n_agents, 1),
                            "done": done, "terminated": done.clone()}, [E, steps]),
    }, [E, steps])


def test_an_env_done_early_is_counted_once():
    """Env 0 terminates at step 2 and again at 5, env 1 at step 4, env 2 times out at the last step:
    3 episodes, each env's first, with returns 3, 5 and 8 (per-agent reward 1 per step)."""
    cfg = _cfg("env.max_steps=8")
    rollout = _rollout([[2, 5, 7], [4, 7], [7]], steps=8)
    mask = first_episode_mask(rollout)
    assert mask.sum(1).tolist() == [3, 5, 8]
    metrics = evaluation_metrics(cfg, rollout)
    assert metrics["test/episodes"] == 3
    assert metrics["test/reward_mean"] == pytest.approx((3 + 5 + 8) / 3)


def test_a_rollout_that_misses_an_episode_end_is_refused():
    with pytest.raises(RuntimeError, match="finished 1 of 2 episodes"):
        evaluation_metrics(_cfg(), _rollout([[3], []], steps=6))


def test_the_test_phase_runs_exactly_test_episodes_with_early_terminations(tmp_path):
    """A goal tolerance near the arena's diagonal ends most episodes at once; an env that is done
    is not counted again, so test/episodes is test_episodes."""
    cfg = _cfg("safety=none", "env.goal_tolerance=2.5", "test_episodes=5")
    metrics = Trainer(cfg, tmp_path / "run").test()
    assert metrics["test/episodes"] == 5


@pytest.mark.parametrize("algo", ["maddpg", "mappo"])
def test_episode_blocks_collect_exactly_one_episode_per_env_and_train_on_it_alone(algo, tmp_path):
    """collection=episodes (the authors' 100-episode blocks): with episodes that end early, an
    iteration holds exactly env.num_envs episodes, and what the learner and the step rates see
    is those episodes' steps, each ending in its one done; collection=frames starts more."""
    overrides = ["safety=soft", f"algo={algo}", "env.goal_tolerance=1.5", "episodes=12"]
    frames = Trainer(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "frames")
    assert len(frames.train()) > 12  # some episode ended early and the next one started in its block
    blocks = Trainer(_cfg(*overrides, "collection=episodes", cache=tmp_path / "cache"), tmp_path / "blocks")
    seen = []
    real_update = blocks.learner.update
    blocks.learner.update = lambda batch, iteration: seen.append(batch.clone()) or real_update(batch, iteration)
    episodes = blocks.train()
    assert len(episodes) == 12 and len(seen) == 3
    kept = sum(int(collected_steps(batch).numel()) for batch in seen)
    assert kept < 3 * blocks.frames_per_batch  # the steps after an early end were dropped
    assert blocks.train_rates.steps == kept
    for batch in seen:
        done = collected_steps(batch).get(("next", "done")).reshape(-1)
        assert int(done.sum()) == 4  # each env's first episode, ending once
        first_steps = batch.get("is_init").reshape(batch.shape)[:, 0]
        assert bool(first_steps.all())  # every env began the block with a reset
    lengths = [int(m.sum()) for batch in seen for m in batch.get(("collector", "mask"))]
    if algo == "maddpg":
        assert len(blocks.learner.buffer) == kept == sum(lengths)


# -- per-agent gradient clipping -----------------------------------------------------------------

def _clipped_grads(scale_agent0: float) -> list[torch.Tensor]:
    torch.manual_seed(0)
    actor = make_actor(3, 10, 2, [16])
    obs = torch.randn(32, 3, 10)
    out = actor(TensorDict({keys.OBSERVATION: obs}, [32])).get(keys.ACTION)  # [32, 3, 2]
    weights = torch.tensor([scale_agent0, 1.0, 1.0])
    (out.pow(2).sum((0, 2)) * weights).sum().backward()
    params = list(actor.parameters())
    norms = clip_grad_norm_per_agent(params, max_norm=0.05)
    assert norms.shape == (3,)
    return [p.grad.clone() for p in params]


def test_one_agents_large_gradient_leaves_the_others_clipped_steps_unchanged():
    base, scaled = _clipped_grads(1.0), _clipped_grads(1000.0)
    for g0, g1 in zip(base, scaled):
        torch.testing.assert_close(g0[1:], g1[1:], rtol=0, atol=0)  # agents 1 and 2: bit for bit
    norm = torch.stack([g[0].pow(2).sum() for g in scaled]).sum().sqrt()
    assert norm == pytest.approx(0.05, rel=1e-4)  # agent 0 is clipped to max_norm on its own


def test_per_agent_clipping_refuses_parameters_without_an_agent_dimension():
    p = torch.nn.Parameter(torch.ones(3, 2))
    q = torch.nn.Parameter(torch.ones(4))
    (p.sum() + q.sum()).backward()
    with pytest.raises(ValueError, match="leading agent dimension of 3"):
        clip_grad_norm_per_agent([p, q], 1.0)


# -- what an infeasible hard QP executes --------------------------------------------------------

def _least_violation_reference(a0, G, h, low, high):
    """Two stages with Clarabel at 1e-10: the least total violation over the box, then the closest
    point with that violation."""
    a = cp.Variable(a0.shape[0])
    violation = cp.sum(cp.pos(G @ a - h))
    box = [a >= low, a <= high]
    first = cp.Problem(cp.Minimize(violation), box)
    first.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    best = first.value
    second = cp.Problem(cp.Minimize(cp.sum_squares(a - a0)), box + [violation <= best + 1e-9])
    second.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return a.value, best


def _infeasible_problems(batch: int, seed: int):
    """Random instances in [-1, 1]^6 with 6 rows, each made infeasible by a pair of opposed rows."""
    gen = torch.Generator().manual_seed(seed)
    n, k = 6, 6
    a0 = torch.rand(batch, n, generator=gen, dtype=torch.float64) * 2 - 1
    G = torch.randn(batch, k, n, generator=gen, dtype=torch.float64)
    h = torch.rand(batch, k, generator=gen, dtype=torch.float64) * 0.5
    G[:, 1] = -G[:, 0]
    h[:, 1] = -h[:, 0] - 0.3  # g.a <= h0 and g.a >= h0 + 0.3: empty
    return a0, G, h


@pytest.mark.parametrize("solver", ["batched", "cvxpylayers"])
def test_least_violation_executes_the_action_of_least_total_row_violation(solver):
    a0, G, h = _infeasible_problems(6, seed=3)
    raw = project(a0, G, h, soft=False, low=-1.0, high=1.0, solver=solver)
    least = project(a0, G, h, soft=False, low=-1.0, high=1.0, solver=solver, on_infeasible="least_violation")
    assert raw.infeasible.all() and least.infeasible.all()  # still flagged and counted as infeasible
    assert (least.status == int(Status.INFEASIBLE)).all()
    torch.testing.assert_close(raw.action, a0.clamp(-1, 1))  # the paper's fallback
    for b in range(a0.shape[0]):
        ref, best = _least_violation_reference(a0[b].numpy(), G[b].numpy(), h[b].numpy(), -1.0, 1.0)
        violation = (G[b] @ least.action[b] - h[b]).clamp(min=0)
        assert violation.sum().item() == pytest.approx(best, abs=1e-6)
        # cvxpylayers (Clarabel) is less accurate with penalties of 1e6 per unit of violation
        np.testing.assert_allclose(least.action[b].numpy(), ref, atol=1e-4 if solver == "batched" else 2e-3)
        torch.testing.assert_close(least.slack[b], violation, atol=1e-6, rtol=0)  # the slack says by how much
        assert violation.sum() < (G[b] @ raw.action[b] - h[b]).clamp(min=0).sum()


def test_least_violation_leaves_solved_instances_alone():
    a0, G, h = _infeasible_problems(4, seed=1)
    h[2:] = 5.0  # instances 2 and 3: every row slack, the answer is a0 itself
    G[2:, 1] = G[2:, 0]
    out = project(a0, G, h, soft=False, low=-1.0, high=1.0, on_infeasible="least_violation")
    assert out.infeasible.tolist() == [True, True, False, False]
    torch.testing.assert_close(out.action[2:], a0[2:])
    assert (out.slack[2:] == 0).all()


def test_least_violation_holds_for_weak_rows():
    """Rows scaled by 0.01 (the weakest well-posed |g| of the module doc): the same sets, but each
    unit of violation weighs 100x less against the distance; the fallback still minimizes the
    violation first (a penalty that did not dominate every move in the box would trade it)."""
    a0, G, h = _infeasible_problems(6, seed=5)
    G, h = 0.01 * G, 0.01 * h
    out = project(a0, G, h, soft=False, low=-1.0, high=1.0, on_infeasible="least_violation")
    for b in range(a0.shape[0]):
        _, best = _least_violation_reference(a0[b].numpy(), G[b].numpy(), h[b].numpy(), -1.0, 1.0)
        violation = (G[b] @ out.action[b] - h[b]).clamp(min=0).sum().item()
        assert violation == pytest.approx(best, abs=1e-8)
    weak = project(a0, G, h, soft=True, rho=10.0, low=-1.0, high=1.0)  # a penalty that trades it
    assert ((G @ weak.action.unsqueeze(-1)).squeeze(-1) - h).clamp(min=0).sum() > 1.5 * (
        (G @ out.action.unsqueeze(-1)).squeeze(-1) - h).clamp(min=0).sum()


def test_the_infeasible_setting_reaches_the_layer(tmp_path):
    with pytest.raises(ValueError, match="on_infeasible='nearest'"):
        project(torch.zeros(1, 2), torch.zeros(1, 1, 2), torch.zeros(1, 1), soft=False, on_infeasible="nearest")
    trainer = Trainer(_cfg("safety=hard", "safety.infeasible=least_violation", cache=tmp_path / "cache"),
                      tmp_path / "run")
    assert trainer.safety_layer.on_infeasible == "least_violation"
    assert _cfg("safety=paper_hard").safety.infeasible.value == "raw"


# -- a soft instance the solver does not finish ---------------------------------------------------

def test_a_soft_instance_the_solver_does_not_finish_keeps_its_best_point_with_its_slack():
    """The batched backend starved (one interior-point iteration, no active-set rounds): every
    instance is unfinished. A soft problem always has an answer, so each comes back APPROXIMATE,
    meeting its rows with its slack, no worse by the soft objective than the clipped action (the
    old fallback), and better than it on most instances."""
    from safe_torchrl.safety.solvers import batched
    from safe_torchrl.safety.solvers.options import SolverOptions
    from safe_torchrl.safety.solvers.result import rows_satisfied

    gen = torch.Generator().manual_seed(4)
    B, K, n = 16, 20, 6
    a0 = 1.5 * torch.randn(B, n, generator=gen, dtype=torch.float64)
    G = torch.randn(B, K, n, generator=gen, dtype=torch.float64)
    h = torch.randn(B, K, generator=gen, dtype=torch.float64) - 0.5
    starved = SolverOptions(checkpoints_many_rows=((1,), (1,)), float32_checkpoints_many_rows=((), ()),
                            soft_tries_hard_first=False, checkpoint_pdas_rounds=0, final_pdas_rounds=0)
    box = torch.ones(B, n, dtype=torch.float64)
    rho = 20.0
    out = batched.solve(a0, G, h, soft=True, rho=rho / 2, low=-box, high=box, options=starved)  # project's rho
    assert (out.status == int(Status.APPROXIMATE)).all() and not out.infeasible.any()
    assert rows_satisfied(G, h, out.action, out.slack).all() and (out.action.abs() <= 1).all()

    def objective(a):
        return ((a - a0) ** 2).sum(-1) + rho * (torch.einsum("bkn,bn->bk", G, a) - h).clamp(min=0).sum(-1)

    clip = a0.clamp(-1, 1)
    assert (objective(out.action) <= objective(clip) + 1e-12).all()
    assert (objective(out.action) < objective(clip) - 1e-6).float().mean() > 0.5
    exact = batched.solve(a0, G, h, soft=True, rho=rho / 2, low=-box, high=box)  # unstarved: the optimum
    assert (exact.status == int(Status.SOLVED)).all()
    assert (objective(exact.action) <= objective(out.action) + 1e-9).all()


# -- the cvxpylayers backend's contract -----------------------------------------------------------

def test_cvxpylayers_flags_infeasible_only_with_a_checked_certificate():
    a0, G, h = _infeasible_problems(4, seed=2)
    out = project(a0, G, h, soft=False, low=-1.0, high=1.0, solver="cvxpylayers")
    assert out.infeasible.all() and (out.status == int(Status.INFEASIBLE)).all()


def test_cvxpylayers_without_a_proof_is_unsolved_not_infeasible(monkeypatch):
    """Phase 1 calls a feasible instance infeasible (injected): without a Farkas certificate the
    instance is UNSOLVED, not INFEASIBLE; it executes the clipped action, so it is flagged (the
    step's fallback is counted); the others are solved."""
    from safe_torchrl.safety.solvers import cvxpylayers as backend

    a0 = torch.tensor([[0.9, 0.9], [0.9, 0.9]], dtype=torch.float64)
    G = torch.tensor([[[1.0, 0.0]], [[1.0, 0.0]]], dtype=torch.float64)
    h = torch.tensor([[0.5], [0.5]], dtype=torch.float64)
    monkeypatch.setattr(backend, "_infeasible", lambda *args: torch.tensor([True, False]))
    out = project(a0, G, h, soft=False, low=-1.0, high=1.0, solver="cvxpylayers")
    assert out.status.tolist() == [int(Status.UNSOLVED), int(Status.SOLVED)]
    assert out.infeasible.tolist() == [True, False]
    torch.testing.assert_close(out.action[0], a0[0])  # the clipped action (inside the box already)
    torch.testing.assert_close(out.action[1], torch.tensor([0.5, 0.9], dtype=torch.float64), atol=1e-6, rtol=0)


def test_cvxpylayers_solver_failures_are_unsolved_or_approximate_never_infeasible(monkeypatch):
    """Clarabel fails on every instance (injected): hard instances are UNSOLVED (the clipped
    action, flagged as the fallback); soft ones keep the clip with the slack that meets their rows
    (APPROXIMATE, not flagged: that is a solution of the soft problem's rows)."""
    from safe_torchrl.safety.solvers import cvxpylayers as backend
    from safe_torchrl.safety.solvers.result import rows_satisfied

    def fail(layer, params):
        raise RuntimeError("solver failed")

    monkeypatch.setattr(backend, "_solve_layer", fail)
    a0 = torch.tensor([[0.9, 0.9], [1.5, -0.2]], dtype=torch.float64)
    G = torch.tensor([[[1.0, 0.0]], [[1.0, 1.0]]], dtype=torch.float64)
    h = torch.tensor([[0.5], [0.1]], dtype=torch.float64)
    hard = project(a0, G, h, soft=False, low=-1.0, high=1.0, solver="cvxpylayers")
    assert (hard.status == int(Status.UNSOLVED)).all() and hard.infeasible.all()
    torch.testing.assert_close(hard.action, a0.clamp(-1, 1))
    soft = project(a0, G, h, soft=True, rho=10.0, low=-1.0, high=1.0, solver="cvxpylayers")
    assert (soft.status == int(Status.APPROXIMATE)).all() and not soft.infeasible.any()
    assert rows_satisfied(G, h, soft.action, soft.slack).all()


def test_unsolved_hard_instances_are_flagged_as_the_fallback_they_execute(monkeypatch):
    """A starved batched schedule (one checkpoint at 3 iterations, no polish rounds) leaves most
    hard instances UNSOLVED: each executes its clipped action and is flagged, so the layer's
    ``infeasible`` and the runs' ``infeasible_step_rate`` count every fallback."""
    import dataclasses

    from safe_torchrl.safety.solvers import batched

    starved = dataclasses.replace(batched.OPTIONS, few_rows_rounds=1, checkpoints_few_rows=((3,), (3,)),
                                  checkpoints_many_rows=((3,), (3,)), float32_checkpoints_many_rows=((), ()),
                                  checkpoint_pdas_rounds=0, final_pdas_rounds=0)
    monkeypatch.setattr(batched, "OPTIONS", starved)
    gen = torch.Generator().manual_seed(0)
    a0 = torch.rand(400, 6, generator=gen, dtype=torch.float64) * 2 - 1
    G = torch.randn(400, 20, 6, generator=gen, dtype=torch.float64)
    h = torch.rand(400, 20, generator=gen, dtype=torch.float64) * 0.3 - 0.1
    out = project(a0, G, h, soft=False, low=-1.0, high=1.0)
    unsolved = out.status == int(Status.UNSOLVED)
    assert unsolved.sum() > 100
    fallback = unsolved | (out.status == int(Status.INFEASIBLE))
    assert torch.equal(out.infeasible, fallback)
    torch.testing.assert_close(out.action[unsolved], a0[unsolved].clamp(-1, 1))
