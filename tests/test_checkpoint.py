"""Checkpoints and resume: resumed = uninterrupted on the CPU, to the last digit; atomic writes;
damaged checkpoints and meaning-changing overrides refused by name; a real kill -9."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from safe_torchrl import checkpoint as checkpoint_module
from safe_torchrl import trainer as trainer_module
from safe_torchrl.checkpoint import CHECKPOINT, CheckpointError, load_checkpoint, save_checkpoint
from safe_torchrl.trainer import train
from test_train import ROOT, _cfg, _run_metrics

# goal_tolerance 0.7 ends episodes early, so at some iteration boundaries an env is mid-episode
OVERRIDES = ["safety=hard", "env.init=unsafe", "episodes=24", "safety.margin=0.5", "env.goal_tolerance=0.7"]


def _interrupted(tmp_path, monkeypatch, stop_at_update: int, overrides=OVERRIDES):
    """Run ``overrides`` until just before the ``stop_at_update``-th iteration's update (the step
    the trainer runs right before handing the batch to the learner), as if killed there."""
    real, calls = trainer_module.Trainer.count_projection_faults, {"n": 0}

    def before_update(self):
        calls["n"] += 1
        if calls["n"] == stop_at_update:
            raise KeyboardInterrupt("killed")
        return real(self)

    monkeypatch.setattr(trainer_module.Trainer, "count_projection_faults", before_update)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "cut")
    monkeypatch.setattr(trainer_module.Trainer, "count_projection_faults", real)


def test_resumed_equals_uninterrupted_mid_episode(tmp_path, monkeypatch):
    full = train(_cfg(*OVERRIDES, cache=tmp_path / "cache"), tmp_path / "full")
    assert full["train/episodes"] > 24  # an episode restarted early: some boundary is mid-episode
    _interrupted(tmp_path, monkeypatch, stop_at_update=4)
    assert load_checkpoint(tmp_path / "cut")["iterations_done"] == 3
    resumed = train(_cfg(*OVERRIDES, cache=tmp_path / "cache"), tmp_path / "cut", resume=True)
    assert resumed["resumed_from_iteration"] == 3
    assert _run_metrics(resumed) == _run_metrics(full)


def test_resumed_equals_uninterrupted_with_episode_blocks(tmp_path, monkeypatch):
    """collection=episodes resets every env at each block's start: a resume (whose collector's
    own reset restores the saved env) still continues the run to the last digit."""
    overrides = [*OVERRIDES, "collection=episodes"]
    full = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "full")
    assert full["train/episodes"] == 24
    _interrupted(tmp_path, monkeypatch, stop_at_update=4, overrides=overrides)
    resumed = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "cut", resume=True)
    assert resumed["resumed_from_iteration"] == 3
    assert _run_metrics(resumed) == _run_metrics(full)


def test_a_kill_while_writing_leaves_the_previous_checkpoint_intact(tmp_path, monkeypatch):
    save_checkpoint(tmp_path, {"iterations_done": 1, "weights": torch.ones(1000)})
    real_save = torch.save

    def dies_half_way(obj, f, *args, **kwargs):
        f.write(b"\x80\x02half a checkpoint")
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(checkpoint_module.torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, {"iterations_done": 2, "weights": torch.zeros(1000)})
    monkeypatch.setattr(checkpoint_module.torch, "save", real_save)
    intact = load_checkpoint(tmp_path)
    assert intact["iterations_done"] == 1 and torch.equal(intact["weights"], torch.ones(1000))


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "other format"])
def test_a_damaged_checkpoint_is_refused_with_its_path_and_reason(damage, tmp_path):
    path = save_checkpoint(tmp_path, {"iterations_done": 1, "weights": torch.ones(1000)})
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(os.urandom(len(data)))
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        torch.save({"format": 999}, path)
    with pytest.raises(CheckpointError, match=str(path).replace(".", r"\.")) as error:
        load_checkpoint(tmp_path)
    assert "not resumed from" in str(error.value)
    with pytest.raises(CheckpointError, match="is not a run directory"):
        load_checkpoint(tmp_path / "elsewhere")
    (tmp_path / "metrics.json").write_text("{}")
    path.unlink()
    with pytest.raises(CheckpointError, match="does not exist: the run wrote no checkpoint"):
        load_checkpoint(tmp_path)


def test_resume_refuses_changed_settings_by_name_and_may_extend_the_run(tmp_path):
    first = train(_cfg("safety=soft", cache=tmp_path / "cache"), tmp_path / "run")
    before = (tmp_path / "run" / "metrics.json").read_text()
    with pytest.raises(CheckpointError, match=r"seed=5 \(the run has 0\)"):
        train(_cfg("safety=soft", "seed=5", cache=tmp_path / "cache"), tmp_path / "run", resume=True)
    with pytest.raises(CheckpointError, match="episodes=4 is below"):
        train(_cfg("safety=soft", "episodes=4", cache=tmp_path / "cache"), tmp_path / "run", resume=True)
    assert (tmp_path / "run" / "metrics.json").read_text() == before  # a refused resume touches nothing
    extended = train(_cfg("safety=soft", "episodes=16", cache=tmp_path / "cache"), tmp_path / "run", resume=True)
    assert extended["train/episodes"] == 2 * first["train/episodes"]
    assert extended["iterations"][:2] == first["iterations"] and len(extended["iterations"]) == 4


def test_kill_9_then_resume_from_the_command_line_equals_an_uninterrupted_run(tmp_path):
    from hydra import compose, initialize_config_dir

    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    args = ["experiment=smoke", "safety=soft", "env.init=unsafe", "episodes=40", "progress=false"]
    victim = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args, f"hydra.run.dir={tmp_path / 'cut'}"],
                              cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline:
        ckpt = tmp_path / "cut" / CHECKPOINT
        if ckpt.exists() and load_checkpoint(tmp_path / "cut")["iterations_done"] >= 3:
            break
        time.sleep(0.05)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=60)
    done = load_checkpoint(tmp_path / "cut")["iterations_done"]
    assert 3 <= done < 10, done  # killed mid-run (10 iterations of 4 episodes)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=args)  # the command line's config
    cfg.safety.model.cache_dir = env["SAFE_TORCHRL_CACHE"]
    train(cfg, tmp_path / "full")  # uninterrupted, in this process: the same code, no interpreter start
    full = json.loads((tmp_path / "full" / "metrics.json").read_text())
    resume = subprocess.run([sys.executable, str(ROOT / "train.py"), f"resume={tmp_path / 'cut'}"], cwd=tmp_path,
                            env=env, capture_output=True, text=True, timeout=300)
    assert resume.returncode == 0, resume.stderr[-2000:]
    resumed = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert resumed["resumed_from_iteration"] == done
    assert _run_metrics(resumed) == _run_metrics(full)
