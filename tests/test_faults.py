"""What a careful user (or an attacker) can do to a run, a cache, a checkpoint and the library:
each is refused before anything is computed or overwritten, with a one-line message naming the
key or the file, or survived without losing what was written."""
import errno
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from command_line import in_process
from safe_torchrl.checkpoint import CHECKPOINT, CheckpointError
from safe_torchrl.config import validate
from safe_torchrl.errors import RunOutputError
from safe_torchrl.trainer import train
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
                                    "nan actor", "history short", "nan loss target", "nan adam moment",
                                    "tracker for 3 envs", "episodes lengths", "buffer storage", "rng torch short",
                                    "rng numpy missing", "train rates str", "nan buffer row", "buffer length 1e9",
                                    "nan env state", "nan history", "negative faults", "config strategy none",
                                    "intervened beyond steps", "negative episode collisions", "buffer cursor",
                                    "optimizer lr", "emptied adam state", "episode rewards str",
                                    "episode lengths short"])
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
    elif damage == "nan loss target":  # the actor and critic fine, the loss's target networks not
        loss = payload["modules"]["loss"]
        name = next(k for k in loss if k.startswith("target_"))
        loss[name] = torch.full_like(loss[name], float("nan"))
    elif damage == "nan adam moment":
        payload["optimizers"]["critic"]["state"][0]["exp_avg_sq"].fill_(float("nan"))
    elif damage == "tracker for 3 envs":
        payload["tracker"]["reward"] = payload["tracker"]["reward"][:3]
    elif damage == "episodes lengths":
        payload["episodes"]["collisions"] = payload["episodes"]["collisions"][:-1]
    elif damage == "buffer storage":
        del payload["buffer"]["_storage"]["_storage"]
    elif damage == "rng torch short":
        payload["rng"]["torch"] = payload["rng"]["torch"][:100]
    elif damage == "rng numpy missing":
        del payload["rng"]["numpy"]
    elif damage == "train rates str":
        payload["train_rates"]["steps"] = "160"
    elif damage == "nan buffer row":
        payload["buffer"]["_storage"]["_storage"]["agents.observation"][3].fill_(float("nan"))
    elif damage == "buffer length 1e9":
        payload["buffer"]["_storage"]["_len"] = 10 ** 9
    elif damage == "nan env state":
        payload["env"]["carried"]["agents"]["observation"].fill_(float("nan"))
    elif damage == "nan history":
        payload["history"][0]["train/reward_mean"] = float("nan")
    elif damage == "negative faults":
        payload["faults"]["checkpoint_failures"] = -5
    elif damage == "config strategy none":
        payload["config"]["safety"]["strategy"] = "none"
    elif damage == "intervened beyond steps":  # an intervention rate of 3125
        payload["train_rates"]["intervened"] = payload["train_rates"]["steps"] * 5000
    elif damage == "negative episode collisions":
        payload["episodes"]["collisions"][0] = -800
    elif damage == "buffer cursor":
        payload["buffer"]["_writer"]["_cursor"] = 10 ** 9
    elif damage == "optimizer lr":  # trained at 1e10 after the resume, the config saying 1e-3
        payload["optimizers"]["critic"]["param_groups"][0]["lr"] = 1e10
    elif damage == "emptied adam state":  # Adam's moments restarted from zero, silently
        payload["optimizers"]["actor"]["state"] = {}
    elif damage == "episode rewards str":  # a traceback after training, and the finished run's results lost
        payload["episodes"]["reward"] = [str(r) for r in payload["episodes"]["reward"]]
    elif damage == "episode lengths short":  # accepted, and the episode length metric silently dropped
        payload["episodes"]["steps"] = payload["episodes"]["steps"][:1]
    else:
        payload["history"] = payload["history"][:-1]
    torch.save(payload, path)
    before = _files(run)
    expected = {"no modules": "lacks modules", "no buffer": "lacks buffer", "format only": "lacks iterations_done",
                "iterations -5": "iterations_done=-5", "iterations 99": "iterations_done=99",
                "nan actor": "non-finite values in modules.actor", "history short": "history rows",
                "nan loss target": "non-finite values in modules.loss.target_",
                "nan adam moment": "non-finite values in optimizers.critic.state.0.exp_avg_sq",
                "tracker for 3 envs": "episode tracker", "episodes lengths": "episode record",
                "buffer storage": "could not be restored", "rng torch short": "random-stream state",
                "rng numpy missing": "random-stream state", "train rates str": "counts that cannot be",
                "nan buffer row": "non-finite values in buffer.agents.observation",
                "buffer length 1e9": "replay buffer says 1000000000 rows", "nan env state": "non-finite values in env",
                "nan history": "non-finite values in history", "negative faults": "checkpoint_failures=-5",
                "config strategy none": "differs from the one", "intervened beyond steps": "> steps=",
                "negative episode collisions": "episodes.collisions holds a negative count",
                "buffer cursor": "cursor 1000000000", "optimizer lr": "optimizers.critic lr=10000000000.0",
                "emptied adam state": "optimizers actor hold no per-parameter state",
                "episode rewards str": "episode record", "episode lengths short": "episode record"}[damage]
    with pytest.raises(CheckpointError, match=expected):
        train(_cfg("safety=soft", "episodes=16", cache=finished_run[1]), run, resume=True)
    assert _files(run) == before  # metrics.json, actor.pt, critic.pt: byte for byte


def test_two_runs_started_together_get_two_directories(tmp_path):
    """Same experiment, safety and seed, started in the same second: they used to share one
    directory (both exit 0, one's results lost). Each now gets its own, created atomically."""
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    jobs = [subprocess.Popen([sys.executable, str(ROOT / "train.py"), "experiment=smoke", "safety=none", "threads=1",
                              "progress=false", f"algo={algo}"], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True) for algo in ("maddpg", "iddpg")]
    for job in jobs:
        assert job.wait(timeout=240) == 0, job.stderr.read()[-2000:]
    runs = sorted((tmp_path / "outputs").glob("*/*/metrics.json"))
    algos = sorted(json.loads(m.read_text())["config"]["algo"]["name"] for m in runs)
    assert algos == ["iddpg", "maddpg"]


def test_a_taken_default_run_directory_name_gets_a_number(tmp_path):
    """The collision itself, without depending on two processes landing in one second."""
    from concurrent.futures import ThreadPoolExecutor

    from safe_torchrl.rundir import unique_run_dir

    name = tmp_path / "outputs" / "day" / "12-00-00_smoke_none_seed0"
    with ThreadPoolExecutor(4) as pool:
        got = sorted(p.name for p in pool.map(lambda _: unique_run_dir(name), range(4)))
    assert got == [name.name, f"{name.name}_2", f"{name.name}_3", f"{name.name}_4"]


def test_a_directory_that_holds_a_run_is_refused_before_hydra_writes_into_it(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    out = _refused("experiment=smoke", "safety=hard", f"hydra.run.dir={run}", cwd=tmp_path, cache=finished_run[1])
    assert out.returncode == 2 and "already holds a run (metrics.json)" in out.stderr and "resume=" in out.stderr
    assert {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_a_run_directory_another_live_process_writes_is_refused_and_a_dead_ones_lock_is_taken_over(
        finished_run, tmp_path):
    from safe_torchrl.rundir import LOCK, RunClaim, RunDirError

    run = _copy(finished_run, tmp_path)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run / LOCK).write_text(f"pid {live.pid} on {socket.gethostname()} since now\n")
        before = _files(run)
        with pytest.raises(RunDirError, match=f"being written by pid {live.pid}"):
            train(_cfg("safety=soft", "episodes=16", cache=finished_run[1]), run, resume=True)
        assert _files(run) == before
    finally:
        live.kill()
        live.wait()
    claim = RunClaim(run, resume=True)  # that pid is gone now: its lock is stale
    assert (run / LOCK).read_text().startswith(f"pid {os.getpid()} ")
    claim.release()
    assert not (run / LOCK).exists()


def test_a_dead_writers_temporary_files_go_with_its_lock(tmp_path):
    """A run killed mid-write leaves ``.<file>.tmp-<pid>`` beside its stale lock: the process that
    takes the directory over removes them, and leaves a live process's alone."""
    from safe_torchrl.rundir import LOCK, RunClaim

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / LOCK).write_text(f"pid {dead.pid} on {socket.gethostname()} since then\n")
        (tmp_path / f".checkpoint.pt.tmp-{dead.pid}").write_bytes(b"half")
        (tmp_path / f".metrics.json.tmp-{live.pid}").write_bytes(b"being written")
        RunClaim(tmp_path, resume=True).release()
        assert sorted(p.name for p in tmp_path.iterdir()) == [f".metrics.json.tmp-{live.pid}"]
    finally:
        live.kill()
        live.wait()


def test_a_command_naming_a_directory_another_live_run_writes_leaves_it_untouched(finished_run, tmp_path):
    """Two commands with one ``hydra.run.dir`` (or a resume of a live run): the second used to be
    refused only inside ``train()``, after Hydra had written its ``.hydra/`` record and log lines
    over the first's. The claim is now taken before Hydra writes: nothing there changes."""
    from safe_torchrl.rundir import LOCK

    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        fresh = tmp_path / "fresh"
        fresh.mkdir()
        (fresh / LOCK).write_text(f"pid {live.pid} on {socket.gethostname()} since now\n")
        run = _copy(finished_run, tmp_path)
        (run / LOCK).write_text(f"pid {live.pid} on {socket.gethostname()} since now\n")
        before = {p.relative_to(run) for p in run.rglob("*")}
        for args, where in ((("experiment=smoke", f"hydra.run.dir={fresh}"), fresh),
                            ((f"resume={run}", "episodes=16"), run)):
            out = _refused(*args, cwd=tmp_path, cache=finished_run[1])
            assert out.returncode == 2 and f"being written by pid {live.pid}" in out.stderr, out.stderr[-2000:]
        assert sorted(p.name for p in fresh.iterdir()) == [LOCK]
        assert {p.relative_to(run) for p in run.rglob("*")} == before
    finally:
        live.kill()
        live.wait()


def test_a_run_written_before_a_key_was_added_resumes(finished_run, tmp_path):
    """A checkpoint of an older version lacks the keys added since (here algo.target_projection and
    env.goal_separation): they count at their defaults instead of as changed settings."""
    from safe_torchrl.resume import resume_config

    run = _copy(finished_run, tmp_path)
    payload = torch.load(run / CHECKPOINT, weights_only=False)
    del payload["config"]["algo"]["target_projection"], payload["config"]["env"]["goal_separation"]
    torch.save(payload, run / CHECKPOINT)
    cfg = _cfg("safety=soft", "episodes=16", cache=finished_run[1])
    cfg.resume = str(run)
    assert resume_config(cfg, ["episodes=16"]).env.goal_separation == 0.0
    changed = _cfg("safety=soft", "episodes=16", "env.goal_separation=0.51", cache=finished_run[1])
    changed.resume = str(run)
    with pytest.raises(ValueError, match="env.goal_separation=0.51"):
        resume_config(changed, ["episodes=16", "env.goal_separation=0.51"])


def test_a_checkpoint_from_another_run_and_a_finished_run_are_not_resumed(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    with pytest.raises(CheckpointError, match="finished run .*raise episodes above 8"):
        train(_cfg("safety=soft", cache=finished_run[1]), run, resume=True)
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["run_id"] = "0" * 32  # another run's metrics beside this checkpoint
    (run / "metrics.json").write_text(json.dumps(metrics))
    before = _files(run)
    with pytest.raises(CheckpointError, match="belongs to run"):
        train(_cfg("safety=soft", "episodes=16", cache=finished_run[1]), run, resume=True)
    assert _files(run) == before


@pytest.mark.parametrize("damage", ["metrics.json missing", "metrics.json truncated", "checkpoint without run id"])
def test_a_checkpoint_that_cannot_be_shown_to_be_the_directorys_is_not_resumed(damage, finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    if damage == "metrics.json missing":
        (run / "metrics.json").unlink()
    elif damage == "metrics.json truncated":
        (run / "metrics.json").write_bytes((run / "metrics.json").read_bytes()[:50])
    else:
        payload = torch.load(run / CHECKPOINT, weights_only=True)
        payload["run_id"] = None
        torch.save(payload, run / CHECKPOINT)
    before = _files(run)
    with pytest.raises(CheckpointError, match="missing or unreadable|no run id"):
        train(_cfg("safety=soft", "episodes=16", cache=finished_run[1]), run, resume=True)
    assert _files(run) == before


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
    assert {"critic.pt", "reward.png", "checkpoint"} <= set(metrics["save_errors"])
    for name in ("actor.pt", "critic.pt", "reward.png", "collisions.png"):  # each written, or named as not
        assert (run / name).is_file() or name in metrics["save_errors"], name
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name]
    assert not (run / CHECKPOINT).exists() and not (run / "critic.pt").exists() and not (run / "reward.png").exists()
    assert torch.load(run / "actor.pt", weights_only=True)  # what is there is whole


def test_hydras_own_record_failing_to_write_is_one_line_and_exit_3(tmp_path):
    """Under a 1 KiB limit Hydra's .hydra/config.yaml fails before the run starts: that was a
    traceback through Hydra's frames."""
    import resource

    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, str(ROOT / "train.py"), "experiment=smoke", "safety=none", "threads=1",
                          f"hydra.run.dir={tmp_path / 'run'}"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=240,
                         preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024)))
    assert out.returncode == 3 and out.stderr.strip().count("\n") == 0, out.stderr[-2000:]
    assert "Hydra could not write the run's record ([Errno 27] File too large); nothing was run" in out.stderr


# -- the command line: refused before Hydra writes anything ----------------------------------------

def _cli(*args, cwd, cache):
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=240)


def _refused(*args, cwd, cache):
    """``_cli`` in this process (tests/command_line.py), for commands that end before any compute."""
    return in_process("train.py", *args, cwd=cwd, env={"SAFE_TORCHRL_CACHE": str(cache)})


@pytest.mark.parametrize("override, message", [
    ("env.n_agents=abc", "env.n_agents=abc is invalid: Value 'abc' of type 'str' could not be converted to Integer"),
    ("env.init=sideways", "env.init=sideways is invalid: Invalid value 'sideways', expected one of [safe, unsafe]"),
    ("safety=hardd", "safety=hardd is invalid: the safety group has no option 'hardd'; choose one of hard, "
                     "lagrangian, none, paper_hard, paper_soft, soft"),
    ("algo=x", "algo=x is invalid: the algo group has no option 'x'; choose one of iddpg, ippo, maddpg, mappo, masac"),
    ("algo.actor_hidden=[64,64", "could not be read: no viable alternative at input '[64,64'"),
])
def test_hydras_refusals_read_as_one_line_that_names_the_override_and_the_fix(override, message):
    """Hydra's own messages ran over 5-12 lines (schema class names, its search path, a stack-trace
    hint); an algorithm's structured schema (``maddpg_schema``) is no option to offer."""
    from hydra import compose, initialize_config_dir

    from safe_torchrl.callbacks import hydra_refusal

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        with pytest.raises(Exception) as error:
            compose("config", overrides=[override])
    line = hydra_refusal(error.value)
    assert message in line and "\n" not in line and "_schema" not in line


@pytest.mark.parametrize("args, message", [
    (["safety=hardd"], "error: config: safety=hardd is invalid: the safety group has no option 'hardd'"),
    (["-m", "safety=hard,hardd"], "point safety=hardd: config: safety=hardd is invalid"),
])
def test_hydras_refusals_of_the_command_line_are_one_line_with_the_fix(args, message, tmp_path):
    """From the command line: exit 2 (was 1), no traceback or Hydra hint, nothing written."""
    out = _cli(*args, cwd=tmp_path, cache=tmp_path / "cache")
    assert out.returncode == 2 and message in out.stderr, out.stderr[-800:]
    assert "Traceback" not in out.stderr and "HYDRA_FULL_ERROR" not in out.stderr and "Warning" not in out.stderr
    assert out.stderr.strip().count("\n") == (1 if "-m" in args else 0)  # a sweep: a header line, then the point
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize("args, message", [
    (["experiment={elsewhere}/x"], "an option of the experiment group"),  # a preset from outside conf/
    (["hydra.run.dir="], "hydra.run.dir=''"),  # the run written into the working directory
    (["-m", "hydra.sweep.dir=", "seed=1,2"], "hydra.sweep.dir=''"),
    (["safety.model.cache_dir="], "safety.model.cache_dir=''"),  # the cache in the working directory
])
def test_paths_that_escape_or_are_empty_are_refused_before_anything_is_written(args, message, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "x.yaml").write_text("# @package _global_\nexperiment: x\nepisodes: 8\n")
    work = tmp_path / "work"
    work.mkdir()
    args = [a.replace("{elsewhere}", os.path.relpath(elsewhere, ROOT / "conf" / "experiment")) for a in args]
    out = _refused(*args, "experiment=smoke" if not args[0].startswith("experiment") else "threads=1", cwd=work,
                   cache=tmp_path / "cache")
    assert out.returncode == 2 and out.stderr.startswith("error: ") and message in out.stderr, out.stderr[-800:]
    assert sorted(p.name for p in work.iterdir()) == [] and sorted(p.name for p in elsewhere.iterdir()) == ["x.yaml"]


def test_a_named_directory_with_other_files_or_that_cannot_be_made_is_refused_with_the_key(tmp_path):
    """``hydra.run.dir=.`` wrote a run among a repository's files; a path under a regular file gave
    a bare OSError."""
    work = tmp_path / "work"
    work.mkdir()
    (work / "notes.txt").write_text("mine")
    out = _refused("experiment=smoke", "hydra.run.dir=.", cwd=work, cache=tmp_path / "cache")
    assert out.returncode == 2 and "hydra.run.dir=. holds other files (notes.txt)" in out.stderr, out.stderr[-800:]
    assert sorted(p.name for p in work.iterdir()) == ["notes.txt"]
    out = _refused("experiment=smoke", f"hydra.run.dir={work / 'notes.txt' / 'run'}", cwd=work, cache=tmp_path / "cache")
    assert out.returncode == 2 and out.stderr.startswith("error: hydra.run.dir: the run's directory cannot be created")
    assert "give hydra.run.dir a directory this user can create and write" in out.stderr


def test_a_sweep_whose_default_directory_is_taken_gets_a_number(tmp_path):
    """Two sweeps started in the same second used to share ``multirun/<date>/<time>``: Hydra
    recomposes each job's config, so renaming it in the callback did not reach the jobs. Every
    name the default can take in the next two minutes is taken here: the sweep's job must land in
    a numbered directory and leave the taken ones as they were."""
    import datetime

    now = datetime.datetime.now()
    taken = {tmp_path / "multirun" / f"{t:%Y-%m-%d}" / f"{t:%H-%M-%S}"
             for t in (now + datetime.timedelta(seconds=s) for s in range(-1, 120))}
    for path in taken:
        path.mkdir(parents=True)
        (path / "other_sweep.txt").write_text("mine")
    out = _cli("-m", "experiment=smoke", "safety=none", "threads=1", "progress=false", "seed=0", cwd=tmp_path,
               cache=tmp_path / "cache")
    assert out.returncode == 0, out.stderr[-2000:]
    assert all(sorted(p.name for p in path.iterdir()) == ["other_sweep.txt"] for path in taken)
    runs = list((tmp_path / "multirun").glob("*/*/0_smoke_none_seed0/metrics.json"))
    assert len(runs) == 1 and runs[0].parent.parent.name.endswith("_2"), runs
    assert (runs[0].parent.parent / "multirun.yaml").is_file()


def test_a_sweep_into_a_directory_that_holds_its_runs_is_refused_before_any_job(tmp_path):
    """``hydra.sweep.dir=<an earlier sweep>``: each job used to be refused only after Hydra had
    written its ``.hydra/`` record over the earlier run's. The whole sweep is now refused at start,
    naming the point and the directory, and nothing there changes."""
    sweep = tmp_path / "sweep"
    held = sweep / "1_smoke_none_seed1"
    held.mkdir(parents=True)
    (held / "metrics.json").write_text("{}")
    out = _refused("-m", "experiment=smoke", "safety=none", "seed=0,1", f"hydra.sweep.dir={sweep}", cwd=tmp_path,
                   cache=tmp_path / "cache")
    assert out.returncode == 2, out.stderr[-2000:]
    assert "safety=none seed=1: its job directory" in out.stderr and f"{held} already holds a run (metrics.json)" in out.stderr
    assert sorted(p.relative_to(sweep).as_posix() for p in sweep.rglob("*")) == [held.name, f"{held.name}/metrics.json"]


@pytest.mark.parametrize("args, message", [
    (["-m", "seed=0,1", "hydra.sweep.subdir=same"], "is also the directory of point"),  # both jobs in one directory
    (["-m", "seed=0", "hydra.sweep.subdir=../out"], "must be a relative path inside the sweep directory"),
    (["-m", "seed=0", "hydra.sweep.subdir={abs}"], "must be a relative path inside the sweep directory"),
    (["hydra.output_subdir=../record"], "hydra.output_subdir='../record' would write outside"),
    (["hydra.job.name=../log"], "hydra.job.name='../log' would write outside"),
])
def test_job_directories_that_leave_the_sweep_or_collide_are_refused_before_any_job(args, message, tmp_path):
    """Each used to run: jobs sharing one directory (the second refused after Hydra wrote over the
    first's record), or a job, Hydra's record or the log written outside the run's directory."""
    args = [a.replace("{abs}", str(tmp_path / "abs")) for a in args]
    (tmp_path / "work").mkdir()
    flags = [a for a in args if a == "-m"]
    out = _refused(*flags, "experiment=smoke", "safety=none", *[a for a in args if a != "-m"],
                   f"hydra.sweep.dir={tmp_path / 'sweep'}",
                   f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path / "work", cache=tmp_path / "cache")
    assert out.returncode == 2 and message in out.stderr, out.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]


def test_a_failing_sweep_job_is_recorded_and_the_others_run(tmp_path):
    """Job 1 fails at run time: its model cache's lock is held by another process for longer than
    its wait (every setting passes the rules); the sweep used to end there. Job 0 runs; the sweep
    exits 1 and lists job 1."""
    from safe_torchrl.fitting import constraint_model_config
    from safe_torchrl.safety.store import cache_entry, config_key

    sweep, free, locked = tmp_path / "sweep", tmp_path / "free", tmp_path / "locked"
    locked.mkdir()
    key = config_key(cache_entry(constraint_model_config(_cfg("safety=soft", "safety.model.lock_timeout_s=1"))))
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, time\n"
        f"f = open({str(locked / f'constraint_model-{key}.lock')!r}, 'a+'); fcntl.flock(f, fcntl.LOCK_EX)\n"
        "print('held', flush=True); time.sleep(300)")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        out = _cli("-m", "experiment=smoke", "safety=soft", "safety.model.lock_timeout_s=1",
                   f"safety.model.cache_dir={free},{locked}", f"hydra.sweep.dir={sweep}", cwd=tmp_path,
                   cache=tmp_path / "cache")
    finally:
        holder.kill()
        holder.wait()
    assert out.returncode == 1, out.stderr[-2000:]
    assert "1 sweep job(s) failed" in out.stderr and "job 1 (" in out.stderr and "lock" in out.stderr
    assert (sweep / "failed_jobs.txt").read_text().count("\n") == 1
    statuses = sorted(json.loads(m.read_text())["status"] for m in sweep.glob("*/metrics.json"))
    assert statuses == ["completed", "failed"]


@pytest.mark.parametrize("points", [["resume={run},{run}", "episodes=16"], ["resume={run}", "episodes=16,24"]])
def test_a_sweep_that_resumes_one_run_twice_is_refused_before_any_job(points, finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    before = _files(run)
    out = _refused("-m", *(p.format(run=run) for p in points), "hydra.sweep.dir=" + str(tmp_path / "sweep"),
                   cwd=tmp_path, cache=finished_run[1])
    assert out.returncode == 2 and "no job started" in out.stderr and "is resumed by point" in out.stderr, \
        out.stderr[-800:]
    assert _files(run) == before and not (tmp_path / "sweep").exists()


def test_a_refused_resume_creates_nothing(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    missing = tmp_path / "no_such_run"
    out = _refused(f"resume={missing}", cwd=tmp_path, cache=finished_run[1])
    assert out.returncode == 2 and "no such run directory" in out.stderr
    assert not missing.exists()
    before = sorted(p.name for p in run.iterdir())
    for bad in ("seed=5", "episodes=4"):  # a changed setting; fewer episodes than the run's 8
        out = _refused(f"resume={run}", bad, cwd=tmp_path, cache=finished_run[1])
        assert out.returncode == 2, out.stderr[-500:]
        assert out.stderr.strip().count("\n") == 0 and "error: config: resume=" in out.stderr
    assert sorted(p.name for p in run.iterdir()) == before  # no new .hydra-resumed-* folder
    # the resumed part's log and Hydra's record went to the other directory, the results to the run's
    out = _refused(f"resume={run}", "episodes=16", f"hydra.run.dir={tmp_path / 'elsewhere'}", cwd=tmp_path,
                   cache=finished_run[1])
    assert out.returncode == 2 and "a resumed run continues in its own directory" in out.stderr, out.stderr[-500:]
    assert sorted(p.name for p in run.iterdir()) == before and not (tmp_path / "elsewhere").exists()


def test_a_checkpoint_older_than_the_runs_results_is_not_resumed(finished_run, tmp_path):
    """A run resumed to completion with checkpoint_every=0 keeps its older checkpoint: resuming that
    one again discarded the finished iterations and overwrote the run's results."""
    from safe_torchrl.trainer import train

    run = _copy(finished_run, tmp_path)
    train(_cfg("safety=soft", "episodes=16", "checkpoint_every=0", cache=finished_run[1]), run, resume=True)
    before = _files(run)
    with pytest.raises(CheckpointError, match="is from iteration 2, but .*records 4 iterations done"):
        train(_cfg("safety=soft", "episodes=24", cache=finished_run[1]), run, resume=True)
    assert _files(run) == before


def test_fewer_episodes_than_the_run_has_are_refused(finished_run, tmp_path):
    from safe_torchrl.trainer import train

    run = _copy(finished_run, tmp_path)
    with pytest.raises(CheckpointError, match="episodes=5 is below the run's episodes=8"):
        train(_cfg("safety=soft", "episodes=5", cache=finished_run[1]), run, resume=True)


# -- settings a physical system cannot have ---------------------------------------------------------

@pytest.mark.parametrize("overrides, key", [
    (["env.spawn_half_width=0.1"], "env.safe_separation"),
    (["env.safe_separation=5"], "env.safe_separation"),
    (["env.goal_separation=5"], "env.goal_separation"),
    (["env.n_agents=20", "env.spawn_half_width=1.0"], "env.safe_separation"),
    (["env.n_agents=100", "safety.model.kind=per_pair"], "safety.model.kind=pairwise"),
])
def test_settings_that_would_hang_or_exhaust_memory_are_refused_at_start_up(overrides, key):
    with pytest.raises(ValueError, match=key):
        validate(_cfg(*overrides))


@pytest.mark.parametrize("overrides, key", [
    (["threads=100000"], "threads=100000"),  # segfaulted in torch's pool, metrics.json left at "started"
    (["safety.model.seed=4294967296"], "safety.model.seed"),
    (["safety.model.val_fraction=0.999", "safety.model.episodes=1", "safety.model.steps_per_episode=100"],
     "safety.model.val_fraction"),  # every transition held out: a reshape traceback in the fit
    (["safety.model.lock_timeout_s=0"], "safety.model.lock_timeout_s"),
    (["env.u_multiplier=1e30"], "env.u_multiplier"),  # the agents never moved: VMAS's speed clamp overflowed
    (["env.collision_penalty=1e39"], "env.collision_penalty"),  # NaN rewards, a "completed" run
    (["env.disturbance=1e39"], "env.disturbance"),
    (["env.collision_penalty=1e19"], "a return reaches"),  # within +-1.8e19, yet every critic update non-finite
    (["test_episodes=100000000"], "test_episodes=100000000 is invalid: the run would need"),  # failed after training
    (["env.u_multiplier=1e-46"], "rounds to 0"),  # > 0 in float64, 0 in float32: failed in the fit
    (["env.goal_tolerance=5"], "counts every agent as arrived"),
    (["env.spawn_half_width=1e19"], "env.spawn_half_width"),  # the fit diverged, blaming its learning rate  # 160 one-step episodes for episodes=8
    (["algo.buffer_size=1000000000000"], "algo.buffer_size=1000000000000 is invalid: the run would need"),
    (["algo.actor_hidden=[1000000,1000000]"], r"algo.actor_hidden=\[1000000, 1000000\] is invalid: the run"),
    (["algo=mappo", "env.num_envs=100000000"], "env.num_envs=100000000 is invalid: the run would need"),
    (["env.max_steps=99999999999"], "env.max_steps=99999999999 is invalid: the run would need"),  # named num_envs
    (["env.spawn_half_width=1e-5"], "from env.spawn_half_width=1e-05"),  # blamed the untouched tolerance only
    (["env.spawn_half_width=1e6"], "no longer resolve one step's motion"),  # "completed", the agents never moved
    (["safety.model.lr=1e10"], "safety.model.lr=10000000000.0 is invalid"),  # diverged after the data were collected
    (["algo=mappo", "algo.minibatch_size=1"], "algo.minibatch_size=1 is invalid"),  # every update skipped
    (["env.observe_k=2"], "env.observe_k=2 is invalid"),  # ignored by the paper's observation, yet recorded
])
def test_values_that_failed_late_are_refused_at_start_up(overrides, key):
    with pytest.raises(ValueError, match=key):
        validate(_cfg(*overrides))


@pytest.mark.parametrize("override", ["safety.rho=-1", "safety.decay=5", "safety.error_margin=9",
                                      "safety.neighbours.k=99", "safety.model.lr=-1", "safety.solver=cvxpylayers",
                                      "safety.infeasible=least_violation", "safety.model.kind=pairwise"])
def test_under_safety_none_every_safety_key_is_ignored_by_one_rule(override):
    """Some were refused (rho, decay, error_margin, neighbours.k, model.lr), some silently ignored."""
    validate(_cfg("safety=none", override))


def test_safety_none_says_once_which_safety_keys_it_ignores(tmp_path, caplog):
    cfg = _cfg("safety=none", "safety.rho=-1", "safety.decay=5", "env.agent_radius=0.2", cache=tmp_path / "cache")
    with caplog.at_level("INFO"):
        metrics = train(cfg, tmp_path / "run")
    said = [r.getMessage() for r in caplog.records if "safety keys are ignored" in r.getMessage()]
    assert metrics["status"] == "completed" and len(said) == 1
    assert "safety.rho=-1" in said[0] and "safety.decay=5" in said[0] and "env." not in said[0]


@pytest.mark.parametrize("name", ["../../elsewhere", "a/b", ".hidden", ""])
def test_an_experiment_name_that_would_place_the_run_elsewhere_is_refused(name):
    """A preset's own ``experiment:`` value names the run directory."""
    cfg = _cfg()
    cfg.experiment = name
    with pytest.raises(ValueError, match="experiment="):
        validate(cfg)


def test_the_largest_seed_runs_its_test_phase():
    """seed + 10000 overflowed numpy's seed range after training; the test seed wraps instead."""
    from safe_torchrl.seeding import test_seed
    from safe_torchrl.trainer import evaluation_rollout
    from safe_torchrl.builders import build_actor

    cfg = _cfg("safety=none", "seed=4294967295")
    validate(cfg)
    assert test_seed(4294967295) == 9999 and test_seed(3) == 10003
    rollout = evaluation_rollout(cfg, build_actor(cfg), num_episodes=2)
    assert rollout.batch_size[0] == 2


def test_a_diverging_fit_is_refused_with_the_learning_rate_to_lower(tmp_path):
    """A learning rate that diverges: the first validation loss is NaN; the fit used to die with a
    TypeError (no best epoch). It names the epoch, the loss and the key. (safety.model.lr=1e30
    itself is now refused at start-up by the float32 rule.)"""
    from safe_torchrl.builders import constraint_model
    from safe_torchrl.safety.fit import FitDiverged

    cfg = _cfg("safety=soft", "safety.model.lr=1e15", "safety.model.patience=2", cache=tmp_path / "cache")
    with pytest.raises(ValueError, match=r"safety\.model\.lr=\S+ is invalid: use a learning rate in \(0, 0\.1\]"):
        validate(cfg)  # refused at start-up; the library's own fit still says it diverged
    with pytest.raises(FitDiverged, match=r"diverged at epoch \d+: .*safety\.model\.lr"):
        constraint_model(cfg)
    assert not list((tmp_path / "cache").glob("*.pt"))  # nothing stored


def test_a_run_stopped_by_sigterm_records_itself_as_failed_and_releases_its_directory(tmp_path):
    """``timeout`` or a scheduler's SIGTERM used to leave metrics.json at "started" and run.lock
    behind, a live run to every later reader."""
    import signal
    import time

    from safe_torchrl.checkpoint import load_checkpoint
    from safe_torchrl.resume import load_resumable

    run = tmp_path / "run"
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    victim = subprocess.Popen([sys.executable, str(ROOT / "train.py"), "experiment=smoke", "safety=none", "threads=1",
                               "episodes=400", "progress=false", f"hydra.run.dir={run}"], cwd=tmp_path, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not ((run / CHECKPOINT).exists() and load_checkpoint(run)["iterations_done"] >= 2):
        time.sleep(0.05)
    victim.send_signal(signal.SIGTERM)
    _, stderr = victim.communicate(timeout=60)
    assert victim.returncode == 143, stderr[-2000:]
    assert "terminated by signal SIGTERM" in stderr and "Traceback" not in stderr
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "SIGTERM" in metrics["error"] and metrics["iterations"]
    assert not (run / "run.lock").exists() and (run / "actor.pt").is_file()
    load_resumable(run)  # and it can be resumed from its last checkpoint


def test_a_resumed_run_whose_new_updates_were_all_skipped_fails():
    """Counted over this process's steps: a resume that skipped every new step used to pass, the
    first part's 100 good steps hiding it."""
    from safe_torchrl.errors import TrainingDiverged
    from safe_torchrl.trainer import check_updates

    with pytest.raises(TrainingDiverged, match="100 of 100 gradient steps"):
        check_updates({"nonfinite_updates": 100, "updates_done": 100}, {"nonfinite_updates": 0, "updates_done": 100})
    check_updates({"nonfinite_updates": 100, "updates_done": 250}, {"nonfinite_updates": 90, "updates_done": 100})


def test_a_directory_that_is_no_run_or_a_run_without_a_checkpoint_says_what_to_do(finished_run, tmp_path):
    """A run that failed before its first checkpoint: a new run there was told to resume it, and the
    resume to start it again there (a circle); a directory that is no run was told it wrote no
    checkpoint."""
    failed = tmp_path / "failed"
    failed.mkdir()
    (failed / "metrics.json").write_text(json.dumps({"status": "failed", "run_id": "0" * 32}))
    out = _refused("experiment=smoke", f"hydra.run.dir={failed}", cwd=tmp_path, cache=finished_run[1])
    assert out.returncode == 2 and "wrote no checkpoint, so it cannot be resumed either" in out.stderr
    assert f"delete {failed}" in out.stderr
    out = _refused(f"resume={failed}", cwd=tmp_path, cache=finished_run[1])
    assert out.returncode == 2 and "there is nothing to resume" in out.stderr and "new directory" in out.stderr
    not_a_run = tmp_path / "configs"  # e.g. a run's .hydra folder
    not_a_run.mkdir()
    (not_a_run / "config.yaml").write_text("seed: 0\n")
    out = _refused(f"resume={not_a_run}", cwd=tmp_path, cache=finished_run[1])
    assert out.returncode == 2 and "is not a run directory" in out.stderr, out.stderr


def test_a_run_that_skipped_most_of_its_updates_fails_and_keeps_what_it_wrote(tmp_path):
    """algo.critic_lr=1e10: 99 of 100 critic steps non-finite, and the run said "completed"."""
    from safe_torchrl.errors import TrainingDiverged

    run = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=r"of \d+ gradient steps were skipped .*algo\.\*_lr"):
        train(_cfg("safety=none", "algo.critic_lr=1e10", "algo.updates_per_iteration=10", cache=tmp_path / "c"), run)
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "TrainingDiverged" in metrics["error"]
    assert metrics["faults"]["nonfinite_updates"] > metrics["faults"]["updates_done"]
    assert "test/reward_mean" in metrics and (run / "actor.pt").is_file()  # measured and written all the same


def test_the_fit_refuses_non_finite_data():
    from safe_torchrl.constraints import CollisionAvoidance
    from safe_torchrl.safety.data import Transitions
    from safe_torchrl.safety.fit import fit_constraint_model

    state = torch.rand(50, 12)
    state[3, 0] = float("nan")
    data = Transitions(state, torch.rand(50, 6), torch.rand(50, 12), 3, state.view(50, 3, 4), state.view(50, 3, 4))
    with pytest.raises(ValueError, match="data.state has 1 non-finite"):
        fit_constraint_model(data, CollisionAvoidance(3, 0.3), progress=False)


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


def test_an_unusable_cache_directory_is_refused_before_the_run_directory_is_written(tmp_path):
    """A cache path under a regular file used to fail once the model was fetched, after the run's
    directory, .hydra/ and metrics.json were written, with a traceback."""
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    out = _refused("experiment=smoke", f"safety.model.cache_dir={a_file / 'c'}", f"hydra.run.dir={tmp_path / 'run'}",
                   cwd=tmp_path, cache=tmp_path / "cache")
    assert out.returncode == 2 and "safety.model.cache_dir=" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists()


def test_a_refusal_inside_the_run_prints_its_message_not_a_traceback(tmp_path):
    """A run that did not train is refused after it ran (its critic's learning rate passes the
    rules, its updates are non-finite): the message names the fix, and no traceback reaches the
    console (they did, for every such refusal)."""
    out = _cli("experiment=smoke", "safety=none", "algo.critic_lr=1e10", f"hydra.run.dir={tmp_path / 'run'}",
               cwd=tmp_path, cache=tmp_path / "cache")
    assert out.returncode == 2 and "lower the learning rates (algo.*_lr)" in out.stderr, out.stderr[-2000:]
    assert "Traceback" not in out.stderr


def test_a_cache_that_cannot_be_written_leaves_the_run_going_with_its_fitted_model(tmp_path, monkeypatch, caplog):
    """The cache is a convenience: a full disk at its write used to end the run (SaveError, which
    train.py did not catch). The fitted model is returned, with a warning."""
    from safe_torchrl.atomic import SaveError
    from safe_torchrl.builders import constraint_model
    from safe_torchrl.safety import store

    def full_disk(path, *args, **kwargs):
        raise SaveError(f"writing {path} failed (OSError: [Errno 27] File too large)")

    monkeypatch.setattr(store, "save_constraint_model", full_disk)
    with caplog.at_level("WARNING"):
        fitted = constraint_model(_cfg("safety=soft", cache=tmp_path / "cache"))
    assert fitted.model is not None and not fitted.reused
    assert "not cached" in caplog.text and not list((tmp_path / "cache").glob("*.pt"))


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


def test_a_cache_lock_held_by_a_stopped_process_is_given_up_with_its_holder(tmp_path):
    """A fitting process stopped with SIGSTOP used to block the next run in flock forever. The wait
    is bounded (safety.model.lock_timeout_s), says who holds the lock, and fits nothing."""
    from safe_torchrl.safety.store import CacheLockTimeout, cached_constraint_model, cache_entry, config_key

    config = {"constraint": "pairwise_distance", "env": {"task": "x"}, "model": {"kind": "per_pair"}}
    lock_path = tmp_path / f"constraint_model-{config_key(cache_entry(config))}.lock"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time\n"
        f"f = open({str(lock_path)!r}, 'a+'); fcntl.flock(f, fcntl.LOCK_EX)\n"
        "f.write(f'pid {os.getpid()} (the test holder)'); f.flush(); print('held', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        fits = []
        with pytest.raises(CacheLockTimeout, match=rf"waited 1 s .*held by pid {holder.pid} .*lock_timeout_s"):
            cached_constraint_model(config, tmp_path, lambda: fits.append(1), lock_timeout_s=1.0)
        assert fits == []
    finally:
        holder.kill()
        holder.wait()


# -- report and evaluate ----------------------------------------------------------------------------

def test_report_skips_each_bad_metrics_file_with_its_reason(finished_run, tmp_path):
    from safe_torchrl.report import collect, plot_cases, table

    good = tmp_path / "runs" / "good"
    good.mkdir(parents=True)
    text = (finished_run[0] / "metrics.json").read_text()
    (good / "metrics.json").write_text(text)
    metrics = json.loads(text)
    bad = {"nan": {**metrics, "train/reward_mean": float("nan")}, "string": {**metrics, "test/collisions_total": "12"},
           "list": [1, 2], "no config": {k: v for k, v in metrics.items() if k != "config"},
           "no strategy": {**metrics, "config": {**metrics["config"], "safety": {}}},
           "no env": {**metrics, "config": {k: v for k, v in metrics["config"].items() if k != "env"}},
           "env without init": {**metrics, "config": {**metrics["config"], "env": {"task": "navigation"}}},
           "seed string": {**metrics, "config": {**metrics["config"], "seed": "3"}},
           "no iterations": {k: v for k, v in metrics.items() if k != "iterations"}}
    for name, content in bad.items():
        (tmp_path / "runs" / name).mkdir()
        (tmp_path / "runs" / name / "metrics.json").write_text(json.dumps(content))
    (tmp_path / "runs" / "bytes").mkdir()
    (tmp_path / "runs" / "bytes" / "metrics.json").write_bytes(b"\xff\xfe{not utf-8")
    collection = collect(tmp_path / "runs")
    assert sum(len(g.runs) for g in collection.groups) == 1
    assert len(collection.skipped) == 10
    reasons = "\n".join(collection.skipped)
    for fragment in ("reward_mean=nan", "test/collisions_total='12'", "a JSON list", "no config", "UnicodeDecodeError",
                     "no config.env", "malformed config (KeyError: 'init')", "config.seed='3'", "(iterations)"):
        assert fragment in reasons
    assert "soft MADDPG" in table(collection) and plot_cases(collection, tmp_path / "plots")  # the report goes on


@pytest.mark.parametrize("damage, message", [
    ("truncated metrics", "cannot be read"), ("no config", "holds no run config"),
    ("unknown key", "does not read"), ("failed run", "status 'failed'"), ("truncated actor", "actor.pt cannot be loaded"),
    ("no constraint model", "trained with the soft layer, but its constraint_model.pt is missing"),
    ("foreign actor", "is not the file this run saved"),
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
    elif damage == "no constraint model":  # evaluate said "trained without a layer" and fitted another model
        (run / "constraint_model.pt").unlink()
    elif damage == "foreign actor":  # another run's weights of the same shapes: scored as this run's
        state = torch.load(run / "actor.pt", weights_only=True)
        torch.save({k: v + 0.01 for k, v in state.items()}, run / "actor.pt")
    else:
        data = (run / "actor.pt").read_bytes()
        (run / "actor.pt").write_bytes(data[: len(data) // 3])
    out = in_process("-m safe_torchrl.evaluate", str(run), env={"SAFE_TORCHRL_CACHE": str(finished_run[1])})
    assert out.returncode == 2, out.stderr[-800:]
    assert message in out.stderr and "Traceback" not in out.stderr
    assert not (run / "eval.json").exists()


def test_evaluate_refuses_zero_video_episodes_before_the_rollout(finished_run):
    from safe_torchrl.evaluate import evaluate

    with pytest.raises(ValueError, match="video_episodes=0"):
        evaluate(finished_run[0], video=True, video_episodes=0)
    assert not (finished_run[0] / "eval.json").exists()


def test_outputs_and_inputs_are_checked_before_the_work(finished_run, tmp_path, capsys, monkeypatch):
    """diagnose A B with B missing used to throw A's finished diagnosis away; an output that cannot
    be written used to fail after the work. (Run as root here, so "cannot be written" is a path
    under a file, which no user can create.)"""
    from safe_torchrl import diagnose, evaluate, report

    a_file = tmp_path / "a_file"
    a_file.write_text("")
    run = _copy(finished_run, tmp_path)
    assert diagnose.main([str(run), str(tmp_path / "missing")]) == 2
    assert "not a run directory (no metrics.json)" in capsys.readouterr().err
    assert diagnose.main([str(run), "--json", str(a_file / "d.json")]) == 2
    with pytest.raises(SystemExit, match="cannot be written"):
        report.main([str(run), "--out", str(a_file / "t.md")])
    with pytest.raises(SystemExit, match="is a file, not a directory"):
        report.main([str(run), "--plots", str(a_file)])
    assert report.main([str(run), "--out", str(tmp_path / "new" / "dir" / "t.md")]) is None  # missing dirs: made
    assert (tmp_path / "new" / "dir" / "t.md").is_file()
    import safe_torchrl.report as report_module
    from safe_torchrl.atomic import SaveError

    def full_disk(path, write, **kwargs):
        raise SaveError(f"writing {path} failed (OSError: [Errno 28] No space left on device)")

    monkeypatch.setattr(report_module, "atomic_write", full_disk)  # the disk fills after the checks: exit 3, one line
    with pytest.raises(SystemExit) as exit_:
        report.main([str(run), "--plots", str(tmp_path / "plots")])
    assert exit_.value.code == 3 and "No space left on device" in capsys.readouterr().err
    monkeypatch.setattr(diagnose, "atomic_write", full_disk)
    assert diagnose.main([str(run), "--json", str(tmp_path / "d.json")]) == 3
    assert "d.json failed" in capsys.readouterr().err
    assert evaluate.main([str(run), "--episodes", "100000000"]) == 2  # failed to allocate in the rollout
    assert "evaluate --episodes 100000000: config: test_episodes=100000000 is invalid: the run would need" in \
        capsys.readouterr().err
    monkeypatch.setattr(evaluate, "atomic_write", full_disk)
    assert evaluate.main([str(run), "--episodes", "2"]) == 3 and "eval.json failed" in capsys.readouterr().err
    (run / "eval.json").mkdir()  # eval.json cannot be written: refused before the rollout
    assert evaluate.main([str(run)]) == 2 and "is a directory" in capsys.readouterr().err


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


@pytest.mark.parametrize("soft", [True, False])
@pytest.mark.parametrize("batch", [[0], [0, 4]])
def test_the_layer_passes_an_empty_batch_through(soft, batch, constraint):
    """An empty batch (a filtered replay sample, a finished env set) used to crash in a reshape."""
    from tensordict import TensorDict

    from safe_torchrl import keys
    from safe_torchrl.safety.layer import SafetyLayer
    from safe_torchrl.safety.model import ConstraintModel

    layer = SafetyLayer(ConstraintModel(30, 6, 6, drift=True), constraint, soft=soft)
    action = torch.rand(*batch, 3, 2)
    out = layer(TensorDict({keys.OBSERVATION: torch.randn(*batch, 3, 10), keys.ACTION: action}, batch))
    assert out.get(keys.ACTION).shape == action.shape and out.get(("safety", "slack")).shape == (*batch, 6)
    assert out.get(("safety", "infeasible")).dtype == torch.bool


@pytest.mark.parametrize("margin", [-0.1, float("nan"), float("inf")])
def test_a_constraint_without_a_radius_refuses_a_margin_that_turns_its_rows_off(margin):
    from safe_torchrl.constraints import CollisionAvoidance

    with pytest.raises(ValueError, match=f"margin={margin}"):
        CollisionAvoidance(3, margin)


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
