"""What a careful user (or an attacker) can do to a run, a cache, a checkpoint and the library:
each is refused before anything is computed or overwritten, with a one-line message naming the
key or the file, or survived without losing what was written."""
import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from safe_torchrl.checkpoint import CHECKPOINT, CheckpointError
from safe_torchrl.config import validate
from safe_torchrl.errors import RunOutputError
from test_train import ROOT, _cfg


def _files(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != "train.log"}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A completed soft smoke run (its directory is copied by each test that damages it)."""
    from safe_torchrl.trainer import train

    root = tmp_path_factory.mktemp("faults")
    train(_cfg("safety=soft", cache=root / "cache"), root / "run")
    return root / "run", root / "cache"


def _copy(finished_run, tmp_path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(finished_run[0], run)
    return run


# -- results lost or overwritten -------------------------------------------------------------------

@pytest.mark.parametrize("damage", ["no modules", "no buffer", "format only", "iterations -5", "iterations 99",
                                    "nan actor", "history short"])
def test_resuming_from_a_bad_checkpoint_is_refused_and_leaves_the_finished_run_as_it_was(damage, finished_run,
                                                                                          tmp_path):
    from safe_torchrl.trainer import train

    run = _copy(finished_run, tmp_path)
    path = run / CHECKPOINT
    payload = torch.load(path, weights_only=True)
    if damage == "no modules":
        del payload["modules"]
    elif damage == "no buffer":
        del payload["buffer"]
    elif damage == "format only":
        payload = {"format": 1}
    elif damage == "iterations -5":
        payload["iterations_done"] = -5
    elif damage == "iterations 99":
        payload["iterations_done"] = 99
    elif damage == "nan actor":
        name = next(iter(payload["modules"]["actor"]))
        payload["modules"]["actor"][name] = torch.full_like(payload["modules"]["actor"][name], float("nan"))
    else:
        payload["history"] = payload["history"][:-1]
    torch.save(payload, path)
    before = _files(run)
    expected = {"no modules": "lacks modules", "no buffer": "lacks buffer", "format only": "lacks iterations_done",
                "iterations -5": "iterations_done=-5", "iterations 99": "iterations_done=99",
                "nan actor": "non-finite actor", "history short": "history rows"}[damage]
    with pytest.raises(CheckpointError, match=expected):
        train(_cfg("safety=soft", cache=finished_run[1]), run, resume=True)
    assert _files(run) == before  # metrics.json, actor.pt, critic.pt: byte for byte


def test_a_full_disk_at_the_final_write_keeps_the_metrics_readable_and_says_so(tmp_path, monkeypatch, caplog):
    """The last metrics.json write fails (ENOSPC): the metrics are logged, no partial file is left,
    the weights are still saved, and RunOutputError (exit code 3 on the command line) names it."""
    from safe_torchrl import trainer as trainer_module

    real_dump, calls = json.dump, []

    def dump(obj, f, **kwargs):
        calls.append(obj.get("status"))
        if obj.get("status") == "completed":
            f.write('{"partial": ')
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_dump(obj, f, **kwargs)

    monkeypatch.setattr(trainer_module.json, "dump", dump)
    run = tmp_path / "run"
    with caplog.at_level("ERROR"), pytest.raises(RunOutputError, match="metrics.json could not be written"):
        trainer_module.train(_cfg("safety=none"), run)
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name]
    assert json.loads((run / "metrics.json").read_text())["status"] == "started"  # the last good write
    assert (run / "actor.pt").stat().st_size > 0
    logged = next(r.getMessage() for r in caplog.records if "the run's metrics" in r.getMessage())
    assert '"status": "completed"' in logged and '"test/episodes": 4' in logged


def test_write_metrics_leaves_no_partial_file(tmp_path, monkeypatch):
    from safe_torchrl import atomic
    from safe_torchrl import trainer as trainer_module

    trainer_module.write_metrics({"status": "started"}, tmp_path)

    def fail(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", fail)
    with pytest.raises(OSError):
        trainer_module.write_metrics({"status": "completed"}, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    assert json.loads((tmp_path / "metrics.json").read_text()) == {"status": "started"}


def test_a_file_size_limit_leaves_no_truncated_file_and_the_command_says_so(tmp_path):
    """Under a 10 KiB file-size limit (``ulimit -f 10``) torch.save raises RuntimeError, not
    OSError, and the PNGs fail half-written: the run still completes, counts the failed
    checkpoints, records every failed save under ``save_errors``, leaves no truncated or
    temporary file under the run's names, and the command exits 3."""
    import resource

    run = tmp_path / "run"
    limit = 10 * 1024
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, str(ROOT / "train.py"), "experiment=smoke", "safety=none", "threads=1",
                          "progress=false", f"hydra.run.dir={run}"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=240,
                         preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    assert out.returncode == 3, out.stderr[-2000:]
    assert "critic.pt" in out.stderr and "save_errors" in out.stderr
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["faults"]["checkpoint_failures"] >= 1
    assert set(metrics["save_errors"]) == {"weights", "plots"}
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name]
    assert not (run / CHECKPOINT).exists() and not (run / "critic.pt").exists() and not (run / "reward.png").exists()
    assert torch.load(run / "actor.pt", weights_only=True)  # what is there is whole


# -- the command line: refused before Hydra writes anything ----------------------------------------

def _cli(*args, cwd, cache):
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=240)


def test_a_refused_resume_creates_nothing(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    missing = tmp_path / "no_such_run"
    out = _cli(f"resume={missing}", cwd=tmp_path, cache=finished_run[1])
    assert out.returncode == 2 and "no such run directory" in out.stderr
    assert not missing.exists()
    before = sorted(p.name for p in run.iterdir())
    for bad in ("seed=5", "episodes=4"):  # a changed setting; fewer episodes than the run's 8
        out = _cli(f"resume={run}", bad, cwd=tmp_path, cache=finished_run[1])
        assert out.returncode == 2, out.stderr[-500:]
        assert out.stderr.strip().count("\n") == 0 and "error: config: resume=" in out.stderr
    assert sorted(p.name for p in run.iterdir()) == before  # no new .hydra-resumed-* folder


def test_fewer_episodes_than_the_run_has_are_refused(finished_run, tmp_path):
    from safe_torchrl.trainer import train

    run = _copy(finished_run, tmp_path)
    with pytest.raises(CheckpointError, match="episodes=5 is below the run's episodes=8"):
        train(_cfg("safety=soft", "episodes=5", cache=finished_run[1]), run, resume=True)


# -- settings a physical system cannot have ---------------------------------------------------------

@pytest.mark.parametrize("overrides, key", [
    (["env.spawn_half_width=0.1"], "env.safe_separation"),
    (["env.safe_separation=5"], "env.safe_separation"),
    (["env.n_agents=20", "env.spawn_half_width=1.0"], "env.safe_separation"),
    (["env.n_agents=100", "safety.model.kind=per_pair"], "safety.model.kind=pairwise"),
])
def test_settings_that_would_hang_or_exhaust_memory_are_refused_at_start_up(overrides, key):
    with pytest.raises(ValueError, match=key):
        validate(_cfg(*overrides))


def test_the_placement_check_lets_the_paper_and_our_scales_through():
    for overrides in ([], ["env.n_agents=20"], ["env.n_agents=10", "safety.model.kind=pairwise"],
                      ["env.init=unsafe", "safety=none", "env.spawn_half_width=0.1"]):
        validate(_cfg(*overrides))


# -- the constraint-model cache ---------------------------------------------------------------------

def _cached_model(cache: Path) -> Path:
    (path,) = [p for p in cache.glob("constraint_model-*.pt")]
    return path


@pytest.mark.parametrize("damage", ["scaled 1e30", "zeros", "another config"])
def test_a_changed_cache_file_is_moved_aside_and_refitted(damage, tmp_path):
    from safe_torchrl.builders import constraint_model

    cfg = _cfg("safety=soft", cache=tmp_path / "cache")
    constraint_model(cfg)
    path = _cached_model(tmp_path / "cache")
    payload = torch.load(path, weights_only=True)
    if damage == "another config":
        payload["config"]["fit"]["episodes"] = 12345
    else:
        factor = 1e30 if damage == "scaled 1e30" else 0.0
        payload["state_dict"] = {k: v * factor for k, v in payload["state_dict"].items()}
    torch.save(payload, path)
    model, _, again, reused = constraint_model(cfg)
    assert again == path and not reused  # refitted
    assert len(list((tmp_path / "cache").glob("*.damaged-*"))) == 1
    assert constraint_model(cfg)[3]  # and the refit is reused next time


def test_an_unusable_cache_directory_is_named_with_the_fix(tmp_path):
    from safe_torchrl.builders import constraint_model
    from safe_torchrl.safety.store import CacheDirError

    a_file = tmp_path / "a_file"
    a_file.write_text("")
    for cache in (a_file, a_file / "below"):
        with pytest.raises(CacheDirError, match="set safety.model.cache_dir"):
            constraint_model(_cfg("safety=soft", cache=cache))


def test_a_cache_whose_lock_cannot_be_taken_is_read_when_it_holds_the_model(tmp_path):
    """A shared read-only model store: no lock can be taken (here: the lock path is a directory),
    but the model is there: it is read, never refitted. Without the model: refused, named."""
    from safe_torchrl.builders import constraint_model
    from safe_torchrl.safety.store import CacheDirError

    cfg = _cfg("safety=soft", cache=tmp_path / "cache")
    constraint_model(cfg)
    path = _cached_model(tmp_path / "cache")
    lock = path.with_suffix(".lock")
    lock.unlink()
    lock.mkdir()
    assert constraint_model(cfg)[3]  # reused
    path.unlink()
    with pytest.raises(CacheDirError, match="cannot be used"):
        constraint_model(cfg)


# -- report and evaluate ----------------------------------------------------------------------------

def test_report_skips_each_bad_metrics_file_with_its_reason(finished_run, tmp_path):
    from safe_torchrl.report import collect

    good = tmp_path / "runs" / "good"
    good.mkdir(parents=True)
    text = (finished_run[0] / "metrics.json").read_text()
    (good / "metrics.json").write_text(text)
    metrics = json.loads(text)
    bad = {"nan": {**metrics, "train/reward_mean": float("nan")}, "string": {**metrics, "test/collisions_total": "12"},
           "list": [1, 2], "no config": {k: v for k, v in metrics.items() if k != "config"},
           "no strategy": {**metrics, "config": {**metrics["config"], "safety": {}}}}
    for name, content in bad.items():
        (tmp_path / "runs" / name).mkdir()
        (tmp_path / "runs" / name / "metrics.json").write_text(json.dumps(content))
    (tmp_path / "runs" / "bytes").mkdir()
    (tmp_path / "runs" / "bytes" / "metrics.json").write_bytes(b"\xff\xfe{not utf-8")
    collection = collect(tmp_path / "runs")
    assert sum(len(g.runs) for g in collection.groups) == 1
    assert len(collection.skipped) == 6
    reasons = "\n".join(collection.skipped)
    for fragment in ("reward_mean=nan", "test/collisions_total='12'", "a JSON list", "no config", "UnicodeDecodeError"):
        assert fragment in reasons


@pytest.mark.parametrize("damage, message", [
    ("truncated metrics", "cannot be read"), ("no config", "holds no run config"),
    ("unknown key", "does not read"), ("failed run", "status 'failed'"), ("truncated actor", "actor.pt cannot be loaded"),
])
def test_evaluate_refuses_a_damaged_run_in_one_line(damage, message, finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    metrics_path = run / "metrics.json"
    metrics = json.loads(metrics_path.read_text())
    if damage == "truncated metrics":
        metrics_path.write_text(metrics_path.read_text()[:100])
    elif damage == "no config":
        metrics_path.write_text(json.dumps({k: v for k, v in metrics.items() if k != "config"}))
    elif damage == "unknown key":
        metrics["config"]["env"]["warp_drive"] = 1
        metrics_path.write_text(json.dumps(metrics))
    elif damage == "failed run":
        metrics["status"] = "failed"
        metrics_path.write_text(json.dumps(metrics))
    else:
        data = (run / "actor.pt").read_bytes()
        (run / "actor.pt").write_bytes(data[: len(data) // 3])
    out = subprocess.run([sys.executable, "-m", "safe_torchrl.evaluate", str(run)], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT),
                                           "SAFE_TORCHRL_CACHE": str(finished_run[1])})
    assert out.returncode == 2, out.stderr[-800:]
    assert message in out.stderr and "Traceback" not in out.stderr
    assert not (run / "eval.json").exists()


def test_evaluate_refuses_zero_video_episodes_before_the_rollout(finished_run):
    from safe_torchrl.evaluate import evaluate

    with pytest.raises(ValueError, match="video_episodes=0"):
        evaluate(finished_run[0], video=True, video_episodes=0)
    assert not (finished_run[0] / "eval.json").exists()


# -- the library ------------------------------------------------------------------------------------

def test_project_refuses_what_it_cannot_project_by_name():
    from safe_torchrl.safety.projection import project

    for kwargs, message in [
        (dict(action=torch.zeros(4, 0), G=torch.zeros(4, 1, 0), h=torch.zeros(4, 1)), "no action to project"),
        (dict(action=torch.zeros(2, 3, device="meta"), G=torch.zeros(2, 1, 3, device="meta"),
              h=torch.zeros(2, 1, device="meta")), "meta tensor"),
    ]:
        with pytest.raises(ValueError, match=message):
            project(**kwargs, soft=False)
    with pytest.raises(ValueError, match="rho='10'"):
        project(torch.zeros(1, 1), torch.zeros(1, 1, 1), torch.zeros(1, 1), soft=True, rho="10")


def test_a_float32_answer_that_overflows_is_flagged_not_finite():
    from safe_torchrl.safety.projection import Status, project

    a = torch.tensor([[3e38, 0.0]])
    G = torch.tensor([[[1.0, 0.0]]])
    h = torch.tensor([[-3e38]])
    out = project(a, G, h, soft=True, rho=1e-3)  # the slack, ~6e38, does not fit in float32
    assert torch.isfinite(out.action).all() and torch.isfinite(out.slack).all()
    assert out.status.item() == int(Status.NOT_FINITE) and out.infeasible.all()
    wide = project(a.double(), G.double(), h.double(), soft=True, rho=1e-3)  # float64 holds it
    assert wide.status.item() == int(Status.SOLVED) and wide.slack.item() == pytest.approx(6e38, rel=1e-6)


def test_the_layer_takes_float64_observations_and_actions(constraint):
    from tensordict import TensorDict

    from safe_torchrl import keys
    from safe_torchrl.safety.layer import SafetyLayer
    from safe_torchrl.safety.model import ConstraintModel

    torch.manual_seed(0)
    model = ConstraintModel(30, 6, 6, drift=True)
    layer = SafetyLayer(model, constraint, soft=True)
    obs = torch.randn(5, 3, 10)
    action = torch.rand(5, 3, 2) * 2 - 1
    single = layer(TensorDict({keys.OBSERVATION: obs, keys.ACTION: action}, [5])).get(keys.ACTION)
    double = layer(TensorDict({keys.OBSERVATION: obs.double(), keys.ACTION: action.double()}, [5])).get(keys.ACTION)
    assert double.dtype == torch.float64
    torch.testing.assert_close(double.float(), single, atol=1e-5, rtol=0)


@pytest.mark.parametrize("kwargs, message", [({"rho": float("inf")}, "rho=inf"), ({"low": -float("inf")}, "finite"),
                                             ({"rho": "10"}, "rho='10'"), ({"on_infeasible": "skip"}, "skip")])
def test_the_layer_refuses_bad_settings_in_its_constructor(kwargs, message, constraint):
    from safe_torchrl.safety.layer import SafetyLayer
    from safe_torchrl.safety.model import ConstraintModel

    with pytest.raises(ValueError, match=message):
        SafetyLayer(ConstraintModel(30, 6, 6), constraint, **kwargs)
