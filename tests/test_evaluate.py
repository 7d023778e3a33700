"""safe_torchrl.evaluate rebuilds a saved run and reproduces its test phase; the video is drawn."""
import json

import pytest
from PIL import Image

from safe_torchrl.evaluate import evaluate, main
from safe_torchrl.trainer import train
from test_train import _cfg


@pytest.fixture(scope="module")
def soft_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    metrics = train(_cfg("safety=soft", "env.init=unsafe", "safety.margin=0.6", cache=root / "cache"), root / "run")
    return root / "run", metrics


def test_evaluate_reproduces_the_runs_test_metrics_and_writes_eval_json(soft_run):
    run, metrics = soft_run
    results = evaluate(run)
    for key, value in metrics.items():
        if key.startswith("test/"):
            assert results[key] == value, key
    stored = json.loads((run / "eval.json").read_text())
    assert stored["test/collisions_total"] == metrics["test/collisions_total"] and stored["safety"] == "soft"
    assert stored["test/intervention_rate"] > 0


def test_evaluate_under_another_layer_and_with_a_video(soft_run):
    run, metrics = soft_run
    none = evaluate(run, safety="none", episodes=3)
    assert none["safety"] == "none" and none["test/episodes"] == 3 and none["test/intervention_rate"] == 0
    assert main([str(run), "--safety", "hard", "--episodes", "2", "--video", "--video-episodes", "1"]) == 0
    gif = Image.open(run / "eval.gif")
    assert gif.n_frames == 20 and gif.size[0] > 100  # one smoke episode, 20 steps (under MAX_FRAMES: each drawn)
    assert json.loads((run / "eval.json").read_text())["safety"] == "hard"
    assert main([str(run), "--episodes", "2", "--video", "--video-episodes", "2", "--video-stride", "3"]) == 0
    assert Image.open(run / "eval.gif").n_frames == 2 * 8  # steps 0, 3, ..., 18 and the last (19), per episode


def test_evaluate_refuses_what_is_not_a_run_or_a_missing_device(soft_run, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a run directory"):  # NotARun
        evaluate(tmp_path)
    with pytest.raises(ValueError, match="device"):
        evaluate(soft_run[0], device="cuda:7")


def test_the_nearest_observation_has_one_size_for_every_team_and_sees_the_nearest_first():
    import torch

    from safe_torchrl import keys
    from safe_torchrl.envs.navigation import make_env

    for n in (2, 3, 9):
        env = make_env(3, n_agents=n, observation="nearest", observe_k=4, seed=n)
        td = env.rand_step(env.reset())["next"]
        obs, state = td[keys.OBSERVATION], td[keys.AGENT_STATE]
        assert obs.shape == (3, n, 4 + 5 * 4) == env.observation_spec[keys.OBSERVATION].shape
        rel = state[..., None, :, :] - state[..., :, None, :]  # [E, N (agent), N (other), 4]
        distance = torch.linalg.vector_norm(rel[..., :2], dim=-1) + torch.eye(n) * 1e9
        order = distance.argsort(-1)[..., : min(4, n - 1)]
        expected = torch.cat([rel.gather(2, order[..., None].expand(-1, -1, -1, 4)),
                              torch.ones(*order.shape, 1)], -1).flatten(2)
        torch.testing.assert_close(obs[..., :2], state[..., 2:4])  # the own velocity, no position
        torch.testing.assert_close(obs[..., 4: 4 + expected.shape[-1]], expected)
        assert (obs[..., 4 + expected.shape[-1]:] == 0).all()  # padding, mask 0, where fewer than 4 exist
        env.close()


@pytest.fixture(scope="module")
def deployable_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("deploy")
    train(_cfg("safety=soft", "env.observation=nearest", "safety.model.kind=pairwise", cache=tmp / "cache"),
          tmp / "run")
    return tmp / "run"


def test_a_nearest_observation_run_deploys_at_another_team_size(deployable_run):
    results = evaluate(deployable_run, n_agents=8, episodes=3)
    stored = json.loads((deployable_run / "eval.json").read_text())
    assert stored["n_agents"] == 8 and stored["trained_n_agents"] == 3 and stored["neighbours_k"] == 4
    assert 0 <= results["test/safety_rate"] <= 1 and 0 <= results["test/reach_rate"] <= 1
    assert results["test/episodes"] == 3 and results["test/step_s"] > 0
    assert main([str(deployable_run), "--n-agents", "1"]) == 2
    every_pair = evaluate(deployable_run, n_agents=6, episodes=2, neighbours=5,
                          layer_settings={"safety.error_margin": 0.05}, max_steps=31)
    assert every_pair["neighbours_k"] == 5 and every_pair["layer_settings"] == {"safety.error_margin": 0.05}
    assert every_pair["max_steps"] == 31 and every_pair["test/episodes"] == 2
    for bad in (["--set", "safety.error_margin=-1"], ["--set", "safety.model.lr=1"], ["--set", "safety.nope=1"],
                ["--set", "env.n_agents=5"], ["--set", "safety.decay"], ["--set", "safety.decay=[1,"]):
        assert main([str(deployable_run), *bad]) == 2, bad
    for bad in (["--n-agents", "6", "--neighbours", "6"], ["--neighbours", "2"], ["--max-steps", "40"],
                ["--n-agents", "6", "--max-steps", "0"]):
        assert main([str(deployable_run), *bad]) == 2


def test_the_scale_bench_times_the_layer_and_the_env_of_a_deployed_run(deployable_run, capsys):
    from safe_torchrl.bench import scale

    body = scale.main([str(deployable_run), "--sizes", "5", "9", "--steps", "2", "--warmup", "0"])
    rows = [line.split("|")[1:-1] for line in body.splitlines() if line.startswith("| 5 ") or line.startswith("| 9 ")]
    assert [int(r[0]) for r in rows] == [5, 9]
    assert all(float(r[2]) > 0 and float(r[4]) > 0 and float(r[7]) > 0 for r in rows)  # VMAS, layer, whole QP
    with pytest.raises(SystemExit):
        scale.main([str(deployable_run), "--sizes", "1"])
    assert "--sizes [1]" in capsys.readouterr().err
    for not_deployable in (deployable_run.parent / "no_such_run", deployable_run / ".hydra"):  # one line, exit 2
        with pytest.raises(SystemExit) as exit_:
            scale.main([str(not_deployable), "--sizes", "5"])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and err.startswith("error: ") and err.count("\n") == 1, err


def test_the_tiled_actor_gives_agent_i_the_training_actor_i_mod_n():
    import torch
    from tensordict import TensorDict

    from safe_torchrl import keys
    from safe_torchrl.algorithms.common import make_actor
    from safe_torchrl.deploy import TiledActor

    actor = make_actor(3, 24, 2, [8])
    obs = torch.randn(5, 7, 24)
    tiled = TiledActor(actor, 3)(TensorDict({keys.OBSERVATION: obs}, [5]))[keys.ACTION]
    for i in range(7):
        team = obs[:, [i - i % 3 + k if i - i % 3 + k < 7 else 0 for k in range(3)]]
        own = actor(TensorDict({keys.OBSERVATION: team}, [5]))[keys.ACTION][:, i % 3]
        torch.testing.assert_close(tiled[:, i], own)


def test_the_rates_count_agents_that_touch_and_agents_at_their_goal():
    import torch
    from tensordict import TensorDict

    from safe_torchrl import keys
    from safe_torchrl.deploy import deployment_rates

    state = torch.zeros(1, 2, 3, 4)
    state[..., 0] = torch.tensor([0.0, 0.2, 2.0])  # agents 0 and 1 within 2 x 0.15 at both steps
    obs = torch.zeros(1, 2, 3, 24)
    obs[0, :, 2, 2] = torch.tensor([0.25, 0.5])  # agent 2 passes within 2 x 0.15 of its goal, ends 0.5 from it
    obs[0, :, 1, 2] = torch.tensor([0.4, 0.01])  # agent 1 ends within the tolerance (0.02)
    start = torch.zeros(1, 2, 3, 24)
    start[0, 0, :2, 2] = torch.tensor([1.0, 3.0])  # 20 steps of at most 0.02 cover 0.4: out of reach
    start[0, 0, 2, 2:4] = torch.tensor([0.2, 0.2])  # agent 2's goal starts 0.28 away: in reach
    rollout = TensorDict({keys.OBSERVATION: start, "next": {keys.AGENT_STATE: state, keys.OBSERVATION: obs,
                                                            "done": torch.zeros(1, 2, 1, dtype=torch.bool)}}, [1, 2])
    rates = deployment_rates(_cfg(), rollout)  # the smoke preset: 20 steps, top speed 0.2, dt 0.1
    assert rates == {"test/safety_rate": pytest.approx(1 / 3), "test/reach_rate": pytest.approx(2 / 3),
                     "test/finish_rate": pytest.approx(1.0), "test/success_rate": pytest.approx(1 / 3),
                     "test/goal_distance_end": pytest.approx(0.51 / 3), "test/goal_in_reach_rate": pytest.approx(1 / 3)}


def test_a_run_with_the_paper_s_observation_is_refused_naming_what_deploys(soft_run):
    with pytest.raises(ValueError, match="env.observation=nearest"):
        evaluate(soft_run[0], n_agents=8)


def test_a_deployment_is_not_refused_for_the_memory_a_learner_would_need_at_its_size(monkeypatch):
    """A deployment builds no critic at its team size (its actors are the training team's): the
    training run's memory estimate refused 256 agents for a critic it never builds."""
    from safe_torchrl import config
    from safe_torchrl.config import validate

    cfg = _cfg("env.observation=nearest", "safety.model.kind=pairwise", "env.n_agents=64",
               "algo.critic_hidden=[500,500]")
    monkeypatch.setattr(config, "physical_memory_bytes", lambda: 2 ** 28)  # a 256 MiB machine
    with pytest.raises(ValueError, match="lower algo.critic_hidden"):
        validate(cfg)
    validate(cfg, training=False)
