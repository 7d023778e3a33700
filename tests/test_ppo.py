"""MAPPO and IPPO behind the layer, and the Lagrangian baseline: the ratio uses the sampled
action, a batch that holds another action is refused, the multiplier follows dual ascent, and
every pipeline step (train, resume, evaluate, report) works for them."""
import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_torchrl import keys
from safe_torchrl.algorithms import LearnerSpec
from safe_torchrl.algorithms.ppo import COST_ADVANTAGE, PPOLearner, check_sampled_actions
from safe_torchrl.builders import build_env, build_lagrangian_cost
from safe_torchrl.config import validate
from safe_torchrl.envs import per_agent_flags
from safe_torchrl.metrics import safety_telemetry
from safe_torchrl.safety.layer import StoreAppliedAction
from safe_torchrl.trainer import Trainer, train
from test_checkpoint import _interrupted
from test_train import _cfg, _run_metrics

UNSAFE = ["env.init=unsafe"]  # agents start overlapping: the layer acts on most early steps


def _first_batch(trainer: Trainer):
    collector = Collector(trainer.env, trainer.policy, frames_per_batch=trainer.frames_per_batch,
                          total_frames=trainer.frames_per_batch)
    batch = next(iter(collector))
    collector.shutdown()
    return batch


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
@pytest.mark.parametrize("strategy", ["none", "hard", "soft", "lagrangian"])
def test_ppo_runs_with_every_strategy(algo, strategy, tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "ppo_cache"
    run = tmp_path_factory.mktemp(f"{algo}_{strategy}")
    metrics = train(_cfg(f"algo={algo}", f"safety={strategy}", *UNSAFE, cache=cache), run)
    stored = json.loads((run / "metrics.json").read_text())
    assert stored["status"] == "completed" and stored["config"]["algo"]["name"] == algo
    assert metrics["train/episodes"] == 8 and metrics["test/episodes"] == 4
    assert (run / "actor.pt").exists() and (run / "critic.pt").exists()
    assert (run / "constraint_model.pt").exists() == (strategy in ("hard", "soft"))
    last = stored["iterations"][-1]
    assert last["train/ppo_first_log_ratio_max"] < 1e-3  # the batch holds the sampled actions
    assert ("train/lagrangian/lambda" in last) == (strategy == "lagrangian")
    if strategy in ("hard", "soft"):
        assert stored["train/intervention_rate"] > 0  # the env's layer acted, and the metrics saw it


def test_the_first_epoch_ratio_is_one_while_the_layer_changes_the_executed_action(tmp_path):
    trainer = Trainer(_cfg("algo=mappo", "safety=soft", *UNSAFE, cache=tmp_path / "cache"), tmp_path / "run")
    batch = _first_batch(trainer)
    changed = batch.get(("next", *keys.INTERVENTION)) > 1e-6
    assert changed.float().mean() > 0.1
    sampled, executed = batch.get(keys.ACTION), batch.get(("next", "agents", "applied_action"))
    assert (sampled[changed] - executed[changed]).abs().max() > 1e-2  # the env ran another action than sampled
    # the metrics read this step's telemetry (the collector also carries the previous step's to the root)
    torch.testing.assert_close(safety_telemetry(batch)["intervention"], batch.get(("next", *keys.INTERVENTION)))
    assert not torch.equal(batch.get(keys.INTERVENTION), batch.get(("next", *keys.INTERVENTION)))
    log_prob = trainer.learner.actor.get_dist(batch.clone(False)).log_prob(sampled)
    log_ratio = log_prob - batch.get(("agents", "action_log_prob"))
    assert log_ratio.abs().max() < 1e-4
    out = trainer.learner.loss(per_agent_flags(batch.clone(False)).reshape(-1)[:64].clone().update(
        {"advantage": torch.ones(64, 3, 1), "value_target": torch.zeros(64, 3, 1)}))
    assert float(out["clip_fraction"]) == 0.0


def test_a_batch_that_holds_another_action_than_the_sampled_one_is_refused(tmp_path):
    cfg = _cfg("algo=mappo", "safety=soft", *UNSAFE, cache=tmp_path / "cache")
    trainer = Trainer(cfg, tmp_path / "run")
    learner, layer = trainer.learner, trainer.safety_layer
    # the layer as a policy module: the batch holds the projection beside the raw action's log-prob
    env = build_env(cfg, num_envs=4, seed=0)
    projected = env.rollout(5, TensorDictSequential(learner.actor, layer))
    with pytest.raises(ValueError, match=r"SafetyLayer's projection .*SafetyTransform\(layer\)"):
        learner.update(projected, 0)
    with pytest.raises(ValueError, match="SafetyTransform"):
        learner.loss(per_agent_flags(projected).reshape(-1))
    with pytest.raises(ValueError, match="part of the env"):
        learner.collection_policy(layer)
    # StoreAppliedAction: the executed action copied over the sampled one
    batch = _first_batch(trainer)
    check_sampled_actions(batch)  # the env-side layer's batch passes
    with pytest.raises(ValueError, match="StoreAppliedAction"):
        learner.update(StoreAppliedAction().inv(batch.clone()), 0)


def test_the_lagrangian_cost_is_one_where_an_agent_is_within_the_margin():
    cfg = _cfg("algo=mappo", "safety=lagrangian")
    state = torch.zeros(1, 3, 4)  # the world's positions and velocities
    state[0, 0, :2] = torch.tensor([0.0, 0.0])
    state[0, 1, :2] = torch.tensor([0.3, 0.0])  # 0.3 < margin 0.33 from agent 0
    state[0, 2, :2] = torch.tensor([1.0, 1.0])
    batch = TensorDict({"next": {"agents": {"state": state}}}, [1])
    cost = build_lagrangian_cost(cfg)(batch)
    assert cost.shape == (1, 3, 1) and cost.flatten().tolist() == [1.0, 1.0, 0.0]


def test_the_lagrangian_cost_counts_every_kind_of_the_task_s_rows():
    """On give_way (agent_agent and agent_obstacle rows) an agent near a wall costs 1 too: the floor
    is the segment y = -0.2, the obstacle margin 0.185."""
    cfg = _cfg("env=give_way", "algo=mappo", "safety=lagrangian")
    segments = build_env(cfg, num_envs=1, seed=0).reset()["world", "segments"]  # the corridor's 8 walls
    state = torch.zeros(1, 2, 4)
    state[0, 0, :2] = torch.tensor([-1.0, -0.03])  # 0.17 from the floor
    state[0, 1, :2] = torch.tensor([1.0, 0.0])  # 0.2 from it, 2 from the other agent
    batch = TensorDict({"next": {"agents": {"state": state}, "world": {"segments": segments}}}, [1])
    assert build_lagrangian_cost(cfg)(batch).flatten().tolist() == [1.0, 0.0]


def test_the_multiplier_follows_dual_ascent_and_weights_the_cost_advantage(tmp_path):
    cfg = _cfg("algo=mappo", "safety=lagrangian", *UNSAFE, cache=tmp_path / "cache")
    env = build_env(cfg, num_envs=4, seed=0)
    spec = LearnerSpec(n_agents=3, observation_dim=10, action_dim=2, device="cpu", iterations=2, frames_per_batch=80,
                       episode_steps=20, cost=lambda b: torch.full((*b.shape, 3, 1), 0.25), cost_budget=2.0,
                       lambda_init=0.5, lambda_lr=0.1)
    learner = PPOLearner(cfg.algo, spec)
    batch = per_agent_flags(env.rollout(20, learner.actor, break_when_any_done=False))
    learner.loss.value_estimator(batch, params=learner.loss.critic_network_params,
                                 target_params=learner.loss.target_critic_network_params)
    reward_advantage = batch.get("advantage").clone()
    logs = learner._lagrangian(batch)
    episode_cost = 0.25 * 20
    assert logs["lagrangian/cost"] == pytest.approx(episode_cost)
    lam = 0.5 + 0.1 * (episode_cost - 2.0)
    assert logs["lagrangian/lambda"] == pytest.approx(lam) and learner.multiplier == pytest.approx(lam)
    torch.testing.assert_close(batch.get("advantage"), (reward_advantage - lam * batch.get(COST_ADVANTAGE)) / (1 + lam))
    learner.spec.cost_budget = 1e6  # far under budget: the multiplier falls to 0, never below
    learner._lagrangian(batch)
    assert learner.multiplier == 0.0


@pytest.mark.parametrize("strategy", ["soft", "lagrangian"])
def test_mappo_resumed_equals_uninterrupted(strategy, tmp_path, monkeypatch):
    overrides = ["algo=mappo", f"safety={strategy}", *UNSAFE, "episodes=16", "safety.lambda_lr=1.0"]
    full = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "full")
    _interrupted(tmp_path, monkeypatch, stop_at_update=3, overrides=overrides)
    resumed = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "cut", resume=True)
    assert resumed["resumed_from_iteration"] == 2
    assert _run_metrics(resumed) == _run_metrics(full)
    if strategy == "lagrangian":
        assert full["iterations"][-1]["train/lagrangian/lambda"] > 0


def test_ppo_evaluates_and_reports_as_its_own_method(tmp_path):
    from safe_torchrl.diagnose import diagnose
    from PIL import Image

    from safe_torchrl.evaluate import evaluate, main as evaluate_main
    from safe_torchrl.report import collect, table

    runs = tmp_path / "runs"
    for algo in ("mappo", "ippo"):
        metrics = train(_cfg(f"algo={algo}", "safety=soft", cache=tmp_path / "cache"), runs / algo)
    train(_cfg("algo=mappo", "safety=lagrangian", cache=tmp_path / "cache"), runs / "lagrangian")
    results = evaluate(runs / "ippo")
    assert all(results[k] == v for k, v in metrics.items() if k.startswith("test/"))
    evaluate(runs / "lagrangian")  # no layer, no constraint model: runs as trained
    assert evaluate_main([str(runs / "mappo"), "--episodes", "1", "--video", "--video-episodes", "1"]) == 0
    assert Image.open(runs / "mappo" / "eval.gif").n_frames == 20
    assert diagnose(runs / "ippo")["test_collisions_total"] == metrics["test/collisions_total"]
    text = table(collect(runs))
    for label in ("| nominal | soft MAPPO |", "| nominal | soft IPPO |", "| nominal | lagrangian MAPPO |"):
        assert label in text, label


@pytest.mark.parametrize("overrides, match", [
    (["safety=lagrangian"], r"safety='lagrangian' is invalid: .*algo=maddpg is off-policy; use algo=mappo"),
    (["algo=iddpg", "safety=lagrangian"], r"algo=iddpg is off-policy"),
    (["algo=mappo", "safety=lagrangian", "safety.cost_budget=-1"], r"safety.cost_budget=-1.0 is invalid"),
    (["algo=mappo", "algo.noise=after_layer"], r"algo.noise='after_layer' is invalid: .*drop algo.noise"),
    (["algo=ippo", "safety.differentiable=true"], r"safety.differentiable=True is invalid: .*sampled action"),
    (["algo=mappo", "algo.minibatch_size=0"], r"algo.minibatch_size=0 is invalid"),
    (["algo=mappo", "algo.lmbda=1.5"], r"algo.lmbda=1.5 is invalid"),
])
def test_bad_learner_settings_are_refused_at_start_up(overrides, match):
    with pytest.raises(ValueError, match=match):
        validate(_cfg(*overrides))


@pytest.mark.parametrize("algo", ["mappo", "ippo", "masac"])
@pytest.mark.parametrize("preset", ["paper_hard", "paper_soft"])
def test_the_paper_presets_set_no_learner_key(algo, preset):
    """The presets are the paper's rows only (the noise order is the learner's default): they
    combine with a learner that has no OU noise, which the old after_layer presets refused."""
    cfg = _cfg(f"algo={algo}", f"safety={preset}")
    validate(cfg)
    assert cfg.algo.get("noise") is None


def test_a_schema_default_config_validates_as_its_learner():
    from omegaconf import OmegaConf

    from safe_torchrl.config import ConfigSchema

    validate(ConfigSchema())  # MADDPG's defaults
    cfg = OmegaConf.structured(ConfigSchema)
    cfg.algo.name = "mappo"
    validate(cfg)
    validate(_cfg("algo=mappo", "safety=paper_soft", "algo.noise=null"))  # the paper's rows under MAPPO


def test_a_saturated_action_starts_the_update_with_a_ratio_of_one(tmp_path):
    """The sampler scores a fresh sample from its pre-tanh value; the loss rescores the stored
    (float32) action through atanh. Where tanh saturates the two disagree, so the learner stores
    the log-probability of the action as stored (StoredActionLogProb)."""
    cfg = _cfg("algo=mappo", "safety=none", cache=tmp_path / "cache")
    trainer = Trainer(cfg, tmp_path / "run")
    actor = trainer.learner.actor
    with torch.no_grad():  # push every loc far out: most samples saturate
        last_bias = [p for name, p in actor.named_parameters() if name.endswith("bias")][-1]
        last_bias[..., :2] += 8.0  # beyond atanh of the largest float32 below 1: the sample is clamped
        last_bias[..., 2:] -= 3.0  # a smaller scale: a sharp density
    batch = _first_batch(trainer)
    action = batch.get(keys.ACTION)
    assert (action.abs() > 0.999).float().mean() > 0.2
    rescored = actor.get_dist(batch.clone(False)).log_prob(action)
    torch.testing.assert_close(rescored, batch.get(("agents", "action_log_prob")), atol=1e-4, rtol=0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # the sampler's own log-probability
        own = actor(batch.select(keys.OBSERVATION, "is_init").clone())
        own_ratio = actor.get_dist(own.clone(False)).log_prob(own.get(keys.ACTION)) - own.get(("agents", "action_log_prob"))
    assert (own_ratio.abs() > 0.2).float().mean() > 0.05
    assert trainer.learner.update(batch, 0).logs["ppo_first_outside_clip"] == 0.0
