"""The algorithm seam, proved by a second learner: ``algo=iddpg`` trains, checkpoints, resumes,
evaluates and reports like MADDPG, in every case and with every safety strategy."""
import json
import math
import re

import pytest
import torch
from tensordict import TensorDict

from safe_torchrl import keys
from safe_torchrl.algorithms import ALGORITHMS, LearnerSpec, build_learner
from safe_torchrl.config import validate
from safe_torchrl import trainer as trainer_module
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


@pytest.mark.parametrize("strategy", ["none", "hard", "soft"])
def test_masac_runs_with_every_strategy(strategy, tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "masac_cache"
    run = tmp_path_factory.mktemp(f"masac_{strategy}")
    metrics = train(_cfg("algo=masac", f"safety={strategy}", "env.init=unsafe", cache=cache), run)
    stored = json.loads((run / "metrics.json").read_text())
    assert stored["status"] == "completed" and stored["config"]["algo"]["name"] == "masac"
    assert metrics["train/episodes"] == 8 and metrics["test/episodes"] == 4
    last = stored["iterations"][-1]
    assert all(math.isfinite(last[f"train/{k}"]) for k in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha"))
    assert last["train/alpha"] != 0.2  # the temperature is learned
    critic = torch.load(run / "critic.pt", weights_only=True)
    assert next(iter(critic.values())).shape[0] == 2  # the twin critics' trained parameters


def test_masac_resumed_equals_uninterrupted(tmp_path, monkeypatch):
    overrides = ["algo=masac", "safety=soft", "env.init=unsafe", "episodes=16"]
    full = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "full")
    _interrupted(tmp_path, monkeypatch, stop_at_update=3, overrides=overrides)
    resumed = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "cut", resume=True)
    assert _run_metrics(resumed) == _run_metrics(full)


def test_masac_evaluates_and_refuses_a_differentiable_layer(tmp_path):
    from safe_torchrl.evaluate import evaluate

    metrics = train(_cfg("algo=masac", "safety=soft", cache=tmp_path / "cache"), tmp_path / "run")
    results = evaluate(tmp_path / "run")
    assert all(results[k] == v for k, v in metrics.items() if k.startswith("test/"))
    with pytest.raises(ValueError, match=r"safety.differentiable=True is invalid: SAC's actor loss"):
        validate(_cfg("algo=masac", "safety.differentiable=true"))
    with pytest.raises(ValueError, match=r"algo=masac is off-policy"):
        validate(_cfg("algo=masac", "safety=lagrangian"))


def test_the_iddpg_critic_of_agent_i_reads_agent_i_only():
    """Q_i(o_i, a_i): changing agent j's observation or action leaves Q_i unchanged, and each actor's
    gradient comes from its own critic only."""
    cfg = _cfg("algo=iddpg")
    spec = LearnerSpec(n_agents=3, observation_dim=10, action_dim=2, device="cpu", iterations=2, frames_per_batch=80,
                       episode_steps=20)
    learner = build_learner(cfg.algo, spec)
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
    cfg.algo.name = "qmix"
    with pytest.raises(ValueError, match=re.escape(f"algo.name='qmix' is invalid: choose one of {sorted(ALGORITHMS)}")):
        validate(cfg)
    assert {"iddpg", "ippo", "maddpg", "mappo", "masac"} <= set(ALGORITHMS)  # the shipped ones; more may register


THROWAWAY = '''"""A throwaway learner for the seam's test: behaviour cloning of the executed action.

Its deterministic actor regresses, each iteration, onto the actions the env executed in its own
noisy rollouts (with a layer: the safe actions), one Adam step per iteration."""
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictSequential
from torch import nn

from safe_torchrl import keys
from safe_torchrl.algorithms import Learner, Update
from safe_torchrl.algorithms.common import make_actor
from safe_torchrl.config import AlgoConfig, check_value
from safe_torchrl.exploration import OrnsteinUhlenbeckNoise


@dataclass
class CloneConfig(AlgoConfig):
    name: str = "clone"
    actor_hidden: list[int] = field(default_factory=lambda: [16])
    critic_hidden: list[int] = field(default_factory=lambda: [16])  # unused: no critic
    lr: float = 1e-3


def check_config(cfg):
    check_value(cfg.algo.lr > 0, "algo.lr", cfg.algo.lr, "a learning rate must be > 0")


class CloneLearner(Learner):
    def __init__(self, algo, spec):
        super().__init__(make_actor(spec.n_agents, spec.observation_dim, spec.action_dim, algo.actor_hidden),
                         nn.Identity())
        self.noise = OrnsteinUhlenbeckNoise(annealing_steps=spec.iterations)
        self.optim = torch.optim.Adam(self.actor.parameters(), lr=algo.lr)

    def collection_policy(self, layer):
        return TensorDictSequential(self.actor, self.noise, *([layer] if layer is not None else []))

    def begin(self, iteration):  # the noise schedule is a function of the iteration, not saved state
        self.noise.anneal(iteration)

    def update(self, batch, iteration):
        target = batch.get(("next", *keys.EXECUTED_ACTION))
        predicted = self.actor(batch.select(keys.OBSERVATION).clone()).get(keys.ACTION)
        loss = (predicted - target).pow(2).mean()
        self.optim.zero_grad()
        loss.backward()
        self.optim.step()
        self.noise.anneal(iteration + 1)
        return Update({"loss_clone": loss.item()})

    def state_dict(self):
        return {"modules": {"actor": self.actor.state_dict(), "critic": {}, "noise": self.noise.state_dict()},
                "optimizers": {"actor": self.optim.state_dict(), "critic": {}}, "buffer": {}}

    def load_state_dict(self, state):
        self.actor.load_state_dict(state["modules"]["actor"])
        self.noise.load_state_dict(state["modules"]["noise"])
        self.optim.load_state_dict(state["optimizers"]["actor"])


def build_learner(algo, spec):
    return CloneLearner(algo, spec)
'''


def test_a_new_algorithm_is_its_module_one_registry_line_and_its_yaml(tmp_path, monkeypatch):
    """The recipe of safe_torchrl/algorithms/__init__.py, as written: nothing else is touched, and
    the new learner trains, resumes, evaluates and reports under its own name."""
    import shutil

    from hydra import compose, initialize_config_dir

    from safe_torchrl.algorithms import Algorithm
    from safe_torchrl.config import register_configs
    from safe_torchrl.evaluate import evaluate
    from safe_torchrl.report import collect, table
    from test_train import ROOT

    (tmp_path / "clone_learner.py").write_text(THROWAWAY)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(ALGORITHMS, "clone", Algorithm("clone_learner", "CLONE", "CloneConfig"))  # the registry line
    conf = tmp_path / "conf"
    shutil.copytree(ROOT / "conf", conf)
    (conf / "algo" / "clone.yaml").write_text("defaults:\n  - clone_schema\n  - _self_\nname: clone\nlr: 3.0e-3\n")
    register_configs()

    def cfg(*overrides):
        with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
            c = compose(config_name="config", overrides=["experiment=smoke", "algo=clone", *overrides])
        c.safety.model.cache_dir = str(tmp_path / "cache")
        return c

    runs = tmp_path / "runs"
    metrics = train(cfg("safety=soft"), runs / "clone")
    assert metrics["status"] == "completed" and "train/loss_clone" in metrics["iterations"][-1]
    results = evaluate(runs / "clone")
    assert all(results[k] == v for k, v in metrics.items() if k.startswith("test/"))
    assert "| nominal | soft CLONE |" in table(collect(runs))
    with pytest.raises(ValueError, match=r"algo.lr=-1.0 is invalid"):
        validate(cfg("algo.lr=-1"))
    overrides = ["safety=soft", "episodes=16"]
    full = train(cfg(*overrides), tmp_path / "full")
    real = trainer_module.Trainer.count_projection_faults
    calls = {"n": 0}

    def killed_at_third(self):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("killed")
        return real(self)

    monkeypatch.setattr(trainer_module.Trainer, "count_projection_faults", killed_at_third)
    with pytest.raises(KeyboardInterrupt):
        train(cfg(*overrides), tmp_path / "cut")
    monkeypatch.setattr(trainer_module.Trainer, "count_projection_faults", real)
    resumed = train(cfg(*overrides), tmp_path / "cut", resume=True)
    assert _run_metrics(resumed) == _run_metrics(full)


POISONED_LOSS = {"maddpg": "loss_value", "masac": "loss_qvalue", "mappo": "loss_critic"}


def _update_with_a_nan_step(algo: str, sync_free: bool, monkeypatch) -> tuple[list, list, object, dict]:
    """One update of ``algo`` whose second gradient step has a NaN loss (NaN gradients too); returns
    the learner's state at the start of every step, the Update, and the final state."""
    from safe_torchrl.algorithms import common
    from safe_torchrl.builders import build_env
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    monkeypatch.setattr(common, "SYNC_FREE_DEVICES", ("cpu",) if sync_free else ("cuda",))
    torch.manual_seed(0)
    cfg = _cfg(f"algo={algo}", *(["algo.updates_per_iteration=4", "algo.batch_size=16"] if algo != "mappo" else
                                 ["algo.epochs=1", "algo.minibatch_size=20"]))
    spec = LearnerSpec(n_agents=3, observation_dim=10, action_dim=2, device="cpu", iterations=2, frames_per_batch=80,
                       episode_steps=20)
    learner = build_learner(cfg.algo, spec)
    assert learner.steps.on_device == sync_free
    assert all(o.defaults["fused"] == (True if sync_free else None) for o in learner.steps.optimizers)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = build_env(cfg, num_envs=4, seed=0).rollout(20, learner.collection_policy(None),
                                                           break_when_any_done=False)
    states, calls, name = [], [0], POISONED_LOSS[algo]

    def snapshot():
        tensors = [t.detach().clone() for t in learner.loss.state_dict().values()]
        tensors += [t.clone() for o in learner.steps.optimizers for s in o.state.values() for t in s.values()]
        return tensors

    if algo == "maddpg":
        original = learner.loss.loss_value

        def poisoned(sample):
            states.append(snapshot())
            calls[0] += 1
            value, info = original(sample)
            return (value * float("nan"), info) if calls[0] == 2 else (value, info)
        monkeypatch.setattr(learner.loss, "loss_value", poisoned)
    else:
        original = learner.loss.forward

        def poisoned(sample):
            states.append(snapshot())
            calls[0] += 1
            out = original(sample)
            return out.set(name, out.get(name) * float("nan")) if calls[0] == 2 else out
        monkeypatch.setattr(learner.loss, "forward", poisoned)
    update = learner.update(batch, 0)
    return states, update, snapshot()


@pytest.mark.parametrize("algo", ["maddpg", "masac", "mappo"])
def test_a_non_finite_loss_skips_its_step_without_a_host_read(algo, monkeypatch):
    """The CUDA path, forced on the CPU (fused Adam's found_inf, the Polyak rate masked to 0): the
    NaN step leaves every parameter, Adam moment, step count and target as it was, bit for bit, is
    counted, and adds nothing to the logged losses; the finite steps are the host-read path's to
    float rounding (fused against foreach Adam)."""
    states, update, final = _update_with_a_nan_step(algo, True, monkeypatch)
    assert len(states) >= 3 and update.nonfinite == 1
    assert all(torch.equal(a, b) for a, b in zip(states[1], states[2]))  # the NaN step changed nothing
    assert not all(torch.equal(a, b) for a, b in zip(states[0], states[1]))  # a finite step did
    assert all(math.isfinite(v) for v in update.logs.values() if isinstance(v, float))
    host_states, host_update, host_final = _update_with_a_nan_step(algo, False, monkeypatch)
    assert host_update.nonfinite == 1 and len(host_states) == len(states)
    for a, b in zip(final, host_final):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    for key, value in host_update.logs.items():
        assert update.logs[key] == pytest.approx(value, rel=1e-4, abs=1e-6)
