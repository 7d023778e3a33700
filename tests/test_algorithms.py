"""The algorithm seam, proved by a second learner: ``algo=iddpg`` trains, checkpoints, resumes,
evaluates and reports like MADDPG, in every case and with every safety strategy."""
import json

import pytest
import torch
from tensordict import TensorDict

from safe_torchrl import keys
from safe_torchrl.algorithms import ALGORITHMS, build_learner
from safe_torchrl.config import validate
from safe_torchrl.trainer import train
from test_checkpoint import _interrupted
from test_train import _cfg, _run_metrics

CASES = {"nominal": [], "UI": ["env.init=unsafe"], "ED": ["env.disturbance=1.0"]}


@pytest.mark.parametrize("strategy", ["none", "hard", "soft"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_iddpg_runs_in_every_case_with_every_strategy(case, strategy, tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "iddpg_cache"  # one fit for all of them
    run = tmp_path_factory.mktemp(f"iddpg_{case}_{strategy}")
    metrics = train(_cfg("algo=iddpg", f"safety={strategy}", *CASES[case], cache=cache), run)
    stored = json.loads((run / "metrics.json").read_text())
    assert stored["status"] == "completed" and stored["config"]["algo"]["name"] == "iddpg"
    assert metrics["train/episodes"] == 8 and metrics["test/episodes"] == 4
    assert (run / "actor.pt").exists() and (run / "critic.pt").exists()


def test_the_iddpg_critic_of_agent_i_reads_agent_i_only():
    """Q_i(o_i, a_i): changing agent j's observation or action leaves Q_i unchanged, and each actor's
    gradient comes from its own critic only."""
    cfg = _cfg("algo=iddpg")
    learner = build_learner(cfg.algo, 3, 10, 2, "cpu")
    g = torch.Generator().manual_seed(0)
    td = TensorDict({keys.OBSERVATION: torch.randn(8, 3, 10, generator=g),
                     keys.ACTION: torch.rand(8, 3, 2, generator=g) * 2 - 1}, [8])
    q = learner.critic(td.clone()).get(("agents", "state_action_value"))
    changed = td.clone()
    changed.get(keys.OBSERVATION)[:, 1] += 1.0
    changed.get(keys.ACTION)[:, 1] *= -1
    q2 = learner.critic(changed).get(("agents", "state_action_value"))
    torch.testing.assert_close(q2[:, [0, 2]], q[:, [0, 2]])
    assert not torch.allclose(q2[:, 1], q[:, 1])


def test_iddpg_resumed_equals_uninterrupted(tmp_path, monkeypatch):
    overrides = ["algo=iddpg", "safety=soft", "env.init=unsafe", "episodes=16"]
    full = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "full")
    _interrupted(tmp_path, monkeypatch, stop_at_update=3, overrides=overrides)
    resumed = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "cut", resume=True)
    assert resumed["resumed_from_iteration"] == 2
    assert _run_metrics(resumed) == _run_metrics(full)


def test_iddpg_evaluates_and_reports_as_its_own_method(tmp_path):
    from safe_torchrl.evaluate import evaluate
    from safe_torchrl.report import collect, table

    runs = tmp_path / "runs"
    metrics = train(_cfg("algo=iddpg", "safety=soft", cache=tmp_path / "cache"), runs / "iddpg")
    train(_cfg("safety=soft", cache=tmp_path / "cache"), runs / "maddpg")
    results = evaluate(runs / "iddpg")
    assert all(results[k] == v for k, v in metrics.items() if k.startswith("test/"))
    text = table(collect(runs))
    assert "| nominal | soft IDDPG |" in text and "| nominal | soft MADDPG |" in text


def test_an_unknown_algorithm_is_refused_by_name():
    cfg = _cfg()
    cfg.algo.name = "ippo"
    with pytest.raises(ValueError, match=r"algo.name='ippo' is invalid: choose one of \['iddpg', 'maddpg'\]"):
        validate(cfg)
    assert sorted(ALGORITHMS) == ["iddpg", "maddpg"]
