"""The training pipeline end to end on the smoke preset, and its command line."""
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from command_line import in_process
from safe_torchrl.config import register_configs, validate
from safe_torchrl.trainer import train

ROOT = Path(__file__).resolve().parents[1]
register_configs()
REQUIRED = ["train/reward_mean", "train/collisions_total", "train/infeasible_episode_fraction",
            "test/reward_mean", "test/collisions_total", "wall_time_s"]


# The replay learners' sizes for tests (the smoke preset sets only keys every learner has, so
# its MADDPG takes 50 updates of 128 an iteration: seconds for a user, minutes over the suite).
REPLAY_SMOKE = {"batch_size": 16, "buffer_size": 200, "updates_per_iteration": 2}


def _cfg(*overrides, cache=None):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["experiment=smoke", *overrides])
    for key, value in REPLAY_SMOKE.items():
        if key in cfg.algo and not any(o.startswith(f"algo.{key}=") for o in overrides):
            cfg.algo[key] = value
    if cache is not None:
        cfg.safety.model.cache_dir = str(cache)
    return cfg


@pytest.mark.parametrize("strategy", ["none", "hard", "soft"])
def test_smoke_run_writes_every_output(strategy, tmp_path):
    metrics = train(_cfg(f"safety={strategy}", cache=tmp_path / "cache"), tmp_path / "run")
    run = tmp_path / "run"
    for name in ["metrics.json", "actor.pt", "critic.pt", "reward.png", "collisions.png"]:
        assert (run / name).stat().st_size > 0, name
    assert (run / "constraint_model.pt").exists() == (strategy != "none")
    assert list((run / "log").rglob("*.csv")), "the CSV logger wrote nothing"
    stored = json.loads((run / "metrics.json").read_text())
    assert stored["status"] == "completed"
    assert stored["config"]["safety"]["strategy"] == strategy
    for key in REQUIRED:
        assert math.isfinite(stored[key]), key
    assert stored["train/episodes"] == 8 and stored["test/episodes"] == 4
    assert metrics["train/collisions_total"] == stored["train/collisions_total"]
    for phase in ("train", "test"):  # the README's step-rate metrics are top-level keys
        for name in ("intervention_rate", "intervention_mean", "slack_mean", "infeasible_step_rate",
                     "collisions_inherited", "collisions_new"):
            assert 0 <= stored[f"{phase}/{name}"] < math.inf, (phase, name)
    assert stored["code"]["commit"] is None or len(stored["code"]["commit"]) == 40
    timing = stored["timing"]
    assert set(timing) == {"setup_s", "train_s", "test_s"} and sum(timing.values()) <= stored["wall_time_s"]


def test_a_pairwise_model_fitted_on_three_agents_trains_six_with_neighbour_rows(tmp_path):
    """The scale setup on a tiny budget: one fit on 3 agents serves a 6-agent run with 2-nearest rows,
    and a second team size reuses the same cached model."""
    common = ("safety=soft", "safety.model.kind=pairwise", "safety.model.fit_agents=3", "safety.neighbours.k=2")
    train(_cfg("env.n_agents=6", *common, cache=tmp_path / "cache"), tmp_path / "six")
    stored = json.loads((tmp_path / "six" / "metrics.json").read_text())
    assert stored["status"] == "completed" and stored["train/episodes"] == 8
    assert stored["constraint_model"]["num_val"] > 0
    model = torch.load(tmp_path / "six" / "constraint_model.pt", weights_only=True)
    assert model["model"]["kind"] == "pairwise" and model["config"]["env"]["n_agents"] == 3
    train(_cfg("env.n_agents=4", *common, cache=tmp_path / "cache"), tmp_path / "four")
    assert len(list((tmp_path / "cache").glob("*.pt"))) == 1  # fitted once, on 3 agents


def test_a_failing_weight_save_keeps_metrics_and_plots(tmp_path, monkeypatch):
    from safe_torchrl import trainer as trainer_module

    def broken_save(obj, path, *args, **kwargs):
        raise OSError(f"disk full while writing {path}")

    monkeypatch.setattr(trainer_module.torch, "save", broken_save)
    metrics = train(_cfg("safety=none", cache=tmp_path / "cache"), tmp_path / "run")
    stored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert stored["status"] == "completed" and "train/reward_mean" in stored
    assert all("disk full" in stored["save_errors"][name] for name in ("actor.pt", "critic.pt"))  # each tried
    assert metrics["save_errors"] == stored["save_errors"] and (tmp_path / "run" / "reward.png").is_file()
    assert stored["faults"]["checkpoint_failures"] == 2  # both iterations' checkpoints failed; the run went on
    assert not list((tmp_path / "run").glob("checkpoint.pt*"))  # and left no partial file
    assert (tmp_path / "run" / "reward.png").exists()  # the plots were still written


def test_a_failed_rewrite_of_metrics_never_leaves_a_clean_record(tmp_path, monkeypatch):
    """The weights fail and so does the rewrite that would record it: the metrics.json left is the
    first write, which says the saves were pending, not that everything was saved."""
    from safe_torchrl import trainer as trainer_module
    from safe_torchrl.errors import RunOutputError

    writes, write = [], trainer_module.write_metrics

    def full_disk_after_first_final_write(metrics, run_dir):
        writes.append(metrics.get("status"))
        if writes.count("completed") > 1:
            raise OSError("No space left on device")
        write(metrics, run_dir)

    def broken_save(obj, path, *args, **kwargs):
        raise OSError(f"disk full while writing {path}")

    monkeypatch.setattr(trainer_module, "write_metrics", full_disk_after_first_final_write)
    monkeypatch.setattr(trainer_module.torch, "save", broken_save)
    with pytest.raises(RunOutputError, match="could not be written"):
        train(_cfg("safety=none", "checkpoint_every=0", cache=tmp_path / "cache"), tmp_path / "run")
    stored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert stored["status"] == "completed" and list(stored["save_errors"]) == ["pending"]


def test_differentiable_safety_trains_end_to_end(tmp_path):
    metrics = train(_cfg("safety=soft", "safety.differentiable=true", "env.init=unsafe", cache=tmp_path / "cache"),
                    tmp_path / "run")
    assert metrics["status"] == "completed"
    assert all(math.isfinite(row["train/loss_actor"]) for row in metrics["iterations"])


def test_soft_layer_intervenes_when_agents_start_close(tmp_path):
    cfg = _cfg("safety=soft", "env.init=unsafe", "safety.margin=0.6", cache=tmp_path / "cache")
    metrics = train(cfg, tmp_path / "run")
    rates = [row["train/intervention_rate"] for row in metrics["iterations"]]
    assert max(rates) > 0.05, rates


def test_constraint_model_is_fitted_once_and_reused(tmp_path):
    train(_cfg("safety=soft", cache=tmp_path / "cache"), tmp_path / "a")
    models = list((tmp_path / "cache").glob("constraint_model-*.pt"))
    train(_cfg("safety=hard", "seed=1", cache=tmp_path / "cache"), tmp_path / "b")
    assert list((tmp_path / "cache").glob("constraint_model-*.pt")) == models
    train(_cfg("safety=soft", "safety.model.drift=false", cache=tmp_path / "cache"), tmp_path / "c")
    assert len(list((tmp_path / "cache").glob("constraint_model-*.pt"))) == 2


def test_failed_run_still_writes_metrics(tmp_path):
    cfg = _cfg("safety=none", cache=tmp_path / "cache")
    cfg.algo.buffer_size = 0  # passes the schema, fails validation inside train()
    with pytest.raises(ValueError, match="algo.buffer_size"):
        train(cfg, tmp_path / "run")
    stored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert stored["status"] == "failed" and "algo.buffer_size" in stored["error"]


def _cli(*args, cache, cwd=ROOT, timeout=240):
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(cache), "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([sys.executable, "train.py", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def _refused(*args, cache, cwd=ROOT):
    """``_cli`` in this process (tests/command_line.py), for commands that end before any compute."""
    return in_process("train.py", *args, cwd=cwd, env={"SAFE_TORCHRL_CACHE": str(cache), "HYDRA_FULL_ERROR": "0"})


@pytest.mark.parametrize("override, message", [
    ("safety.rhoo=3", "rhoo"),
    ("safety.rho=abc", "rho"),
    ("safety=medium", "medium"),
    ("env.init=sideways", "sideways"),
    ("safety.rho=-1", "safety.rho=-1"),
    ("safety.rho=inf", "safety.rho=inf"),
    ("safety.margin=0.1", "safety.margin=0.1"),
    ("env.n_agents=1", "env.n_agents=1"),
    ("safety.solver=qp", "qp"),
    ("algo.name=ippo", "ippo"),
    ("+safety.foo=1", "safety.foo"),
])
def test_wrong_override_fails_at_start_up_with_a_clear_message(override, message, tmp_path):
    out = _refused("experiment=smoke", override, f"hydra.run.dir={tmp_path}/run", cache=tmp_path / "cache")
    assert out.returncode != 0
    assert message in out.stderr + out.stdout
    assert not (tmp_path / "run").exists()  # refused before Hydra made the run directory
    assert not (tmp_path / "cache").exists()  # and before any compute


@pytest.mark.parametrize("override, key", [
    ("safety.rho=inf", "safety.rho=inf"),
    ("env.disturbance=inf", "env.disturbance=inf"),
    ("env.max_speed=nan", "env.max_speed=nan"),
    ("algo.max_grad_norm=0", "algo.max_grad_norm=0"),
    ("algo.max_grad_norm=-1", "algo.max_grad_norm=-1"),
    ("safety.model.lr=0", "safety.model.lr=0"),
    ("seed=-1", "seed=-1"),
    ("env.u_multiplier=0", "env.u_multiplier=0"),
    ("env.goal_tolerance=-0.1", "env.goal_tolerance=-0.1"),
    ("algo.ou_theta=0", "algo.ou_theta=0"),
    ("safety.decay=0", "safety.decay=0"),
    ("safety.decay=1.5", "safety.decay=1.5"),
    ("safety.error_margin=-0.01", "safety.error_margin=-0.01"),
    ("safety.error_margin=0.4", "safety.error_margin=0.4"),
    ("device=cuda:7", "device='cuda:7'"),
    ("device=tpu", "device='tpu'"),
    ("safety.neighbours.k=3", "safety.neighbours.k=3"),  # 3 agents: at most 2 others
    ("safety.neighbours.k=0", "safety.neighbours.k=0"),
    ("safety.neighbours.radius=0.3", "safety.neighbours.radius=0.3"),
    ("safety.model.fit_agents=5", "safety.model.fit_agents=5"),  # per_pair serves its own team only
    ("env.spawn_half_width=0", "env.spawn_half_width=0"),
    ("seed=4294967296", "seed=4294967296"),  # numpy and VMAS take seeds below 2**32
    ("device=cpu:1", "device='cpu:1'"),
    ("safety.model.patience=0", "safety.model.patience=0"),
    ("safety.model.val_fraction=0", "safety.model.patience=5"),  # our presets stop early on a validation share
])
def test_validate_refuses_bad_values_by_name(override, key):
    with pytest.raises(ValueError, match=re.escape(key)):
        validate(_cfg(override))


def test_validate_refuses_a_logger_whose_package_is_missing(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ValueError, match="logger='wandb'.*pip install wandb"):
        validate(_cfg("logger=wandb"))


def test_a_bad_sweep_point_is_refused_before_any_job_starts(tmp_path):
    out = _refused("-m", "experiment=smoke", "safety=none,soft", "env.disturbance=0.5,inf",
               f"hydra.sweep.dir={tmp_path}/sweep", cache=tmp_path / "cache")
    assert out.returncode != 0
    text = out.stderr + out.stdout
    assert "2 sweep point(s) refused" in text
    assert "safety=none env.disturbance=inf" in text and "safety=soft env.disturbance=inf" in text
    assert not (tmp_path / "sweep").exists()  # not one job ran, good ones included


def test_joblib_sweep_runs_two_jobs(tmp_path):
    out = _cli("-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "experiment=smoke", "safety=none,soft",
               f"hydra.sweep.dir={tmp_path}/sweep", cache=tmp_path / "cache", timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    results = sorted((tmp_path / "sweep").rglob("metrics.json"))
    assert len(results) == 2
    strategies = sorted(json.loads(p.read_text())["config"]["safety"]["strategy"] for p in results)
    assert strategies == ["none", "soft"]
    assert all(json.loads(p.read_text())["status"] == "completed" for p in results)
    for log in sorted((tmp_path / "sweep").rglob("train.log")):  # each job's lines say which job they are
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        job = log.parent.name.split("_", 1)[0]
        assert all(f"[job {job}: " in line for line in lines if "][safe_torchrl." in line), log
        assert sum("][safe_torchrl.iterations]" in line for line in lines) == 2


def test_the_console_names_the_run_directory_and_ends_with_a_summary(tmp_path):
    """progress=false: the run directory first, one line per iteration, then a summary a person reads."""
    run = tmp_path / "run"
    out = _cli("experiment=smoke", "safety=soft", "progress=false", f"hydra.run.dir={run}", cache=tmp_path / "cache")
    assert out.returncode == 0, out.stderr[-2000:]
    console = out.stdout + out.stderr
    assert f"run directory: {run}" in console
    iterations = [line for line in console.splitlines() if "][safe_torchrl.iterations]" in line]
    assert len(iterations) == 2 and "iteration 1/2 (4 episodes each" in iterations[0]
    assert "collision pair-steps" in iterations[0] and "so far" in iterations[0]
    lines = console.splitlines()
    end = next(i for i, line in enumerate(lines) if "][safe_torchrl.trainer][INFO] done in" in line)
    tail = lines[end + 1:end + 4]
    assert "training 8 episodes, reward" in tail[0] and "test     4 episodes" in tail[1]
    assert f"results  {run}/: " in tail[2] and "metrics.json" in tail[2]
    assert "{'train/episodes'" not in console  # no raw dict
    log = (run / "train.log").read_text()
    assert log.count("][safe_torchrl.iterations]") == 2 and f"run directory: {run}" in log


def test_with_the_progress_bar_the_iteration_lines_go_to_the_log_only(tmp_path):
    run = tmp_path / "run"
    out = _cli("experiment=smoke", "safety=none", "progress=true", f"hydra.run.dir={run}", cache=tmp_path / "cache")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "][safe_torchrl.iterations]" not in out.stdout + out.stderr
    assert "iterations of 4 episodes" in out.stderr and "collisions_so_far" in out.stderr
    assert (run / "train.log").read_text().count("][safe_torchrl.iterations]") == 2


def test_submitit_local_sweep_runs_two_jobs(tmp_path):
    """The cluster path: Hydra's submitit launcher (here its local mode, as on a SLURM node)."""
    out = _cli("-m", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10", "experiment=smoke",
               "safety=none,soft", f"hydra.sweep.dir={tmp_path}/sweep", cache=tmp_path / "cache", timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    results = sorted((tmp_path / "sweep").rglob("metrics.json"))
    assert sorted(json.loads(p.read_text())["config"]["safety"]["strategy"] for p in results) == ["none", "soft"]
    assert all(json.loads(p.read_text())["status"] == "completed" for p in results)


def test_help_describes_the_groups_presets_and_keys(tmp_path):
    out = _refused("--help", cache=tmp_path / "cache")
    assert out.returncode == 0, out.stderr[-2000:]
    for text in ("safety=paper_soft|paper_hard", "experiment=default|smoke|paper_ui|paper_ed|scale", "docs/CONFIG.md", "resume=<run dir>",
                 "env.disturbance=1.0 (ED)", "submitit_slurm", "error_margin: 0.02"):
        assert text in out.stdout, text


def test_presets_compose_and_validate():
    for preset, check in [("paper_ui", lambda c: c.env.init == "unsafe" and c.episodes == 8000 and c.collection == "episodes"),
                          ("paper_ed", lambda c: c.env.disturbance == 1.0 and c.episodes == 8000),
                          ("default", lambda c: c.episodes <= 8000)]:
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose(config_name="config", overrides=[f"experiment={preset}"])
        validate(cfg)
        assert check(cfg), preset


def test_safety_groups_give_our_rows_and_the_papers():
    """safety=hard|soft compose our rows (drift, barrier decay, robust, model-error reserve);
    safety=paper_hard|paper_soft the paper's; the schema's defaults are soft's."""
    from safe_torchrl.config import SafetyConfig

    ours = {"hard": (0.3, True, 0.02, True), "soft": (0.5, True, 0.02, True),
            "paper_hard": (1.0, False, 0.0, False), "paper_soft": (1.0, False, 0.0, False)}
    for group, expected in ours.items():
        s = _cfg(f"safety={group}").safety
        validate(_cfg(f"safety={group}"))
        assert (s.decay, s.robust, s.error_margin, s.model.drift) == expected, group
        assert s.strategy.value == group.removeprefix("paper_")
    schema = SafetyConfig()
    assert (schema.decay, schema.robust, schema.error_margin, schema.model.drift) == ours["soft"]


def test_the_paper_scale_ed_case_specializes_our_decays_only():
    """conf/specialized/paper_ed_{soft,hard}.yaml: our rows' decay in experiment=paper_ed (1.0 soft, 0.5
    hard), not the paper's rows, not another experiment, and a decay given on the command line wins."""
    def decay(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides)).safety.decay

    assert decay("experiment=paper_ed", "safety=soft") == 1.0
    assert decay("experiment=paper_ed", "safety=hard") == 0.5
    assert decay("experiment=paper_ed", "safety=paper_soft") == decay("experiment=paper_ed", "safety=paper_hard") == 1.0
    assert decay("experiment=paper_ui", "safety=soft") == decay("safety=soft", "env.disturbance=1.0") == 0.5
    assert decay("experiment=paper_ui", "safety=hard") == 0.3
    assert decay("experiment=paper_ed", "safety=soft", "safety.decay=0.5") == 0.5


def test_report_builds_the_table_and_plots_from_runs(tmp_path):
    from safe_torchrl.report import collect, describe, plot_cases, table

    for strategy in ("none", "soft"):
        for seed in (0, 1):
            train(_cfg(f"safety={strategy}", "env.init=unsafe", f"seed={seed}", cache=tmp_path / "cache"),
                  tmp_path / "runs" / f"{strategy}{seed}")
    collection = collect(tmp_path / "runs")
    assert [(g.case, g.strategy, g.seeds) for g in collection.groups] == [("UI", "none", [0, 1]),
                                                                          ("UI", "soft", [0, 1])]
    text = table(collection)
    assert "| UI | MADDPG | - | 2* |" in text and "| UI | soft MADDPG | - | 2* |" in text  # * : fewer than 3 seeds
    collisions = [json.loads((tmp_path / "runs" / f"none{s}" / "metrics.json").read_text())["train/collisions_total"]
                  for s in (0, 1)]
    assert f"{sum(collisions) / 2:.4g} (" in text  # mean with a confidence interval over the two seeds
    assert [p.name for p in plot_cases(collection, tmp_path / "figures")] == ["training_UI.png"]
    assert "2 distinct seed(s) [0, 1]" in describe(collection)


def test_report_never_pools_runs_that_differ_and_names_what_it_skipped(tmp_path):
    from safe_torchrl.report import collect, describe, table

    runs = tmp_path / "runs"
    train(_cfg("safety=soft", "seed=0", cache=tmp_path / "cache"), runs / "a")
    train(_cfg("safety=soft", "seed=1", cache=tmp_path / "cache"), runs / "b")
    train(_cfg("safety=soft", "seed=0", "safety.model.drift=false", cache=tmp_path / "cache"), runs / "c")
    train(_cfg("safety=soft", "seed=0", "safety.margin=0.4", cache=tmp_path / "cache"), runs / "d")
    (runs / "e").mkdir()
    (runs / "e" / "metrics.json").write_text(json.dumps({"status": "failed", "error": "boom"}))
    collection = collect([runs, tmp_path / "missing"])
    sizes = sorted((len(g.runs), g.label) for g in collection.groups)
    assert [n for n, _ in sizes] == [1, 1, 2]  # a and b pool (they differ in the seed only); c, d alone
    labels = " ".join(label for _, label in sizes)
    assert "safety.model.drift=False" in labels and "safety.margin=0.4" in labels
    text, summary = table(collection), describe(collection)
    assert "| 2* |" in text and summary.count("distinct seed") == 3
    assert f"{runs / 'e' / 'metrics.json'}: status 'failed' (boom)" in summary
    assert f"{tmp_path / 'missing'}: no metrics.json found" in summary
    # b at another commit, before a key existed: its own group, unless the caller names both commits as
    # computing the same numbers (then the missing key reads as its default)
    older = json.loads((runs / "b" / "metrics.json").read_text())
    commit = older["code"]["commit"]
    older["code"]["commit"] = "f" * 40
    older["seed"] = older["config"]["seed"] = 2
    del older["config"]["algo"]["target_projection"]
    (runs / "f").mkdir()
    (runs / "f" / "metrics.json").write_text(json.dumps(older))
    assert sorted(len(g.runs) for g in collect(runs).groups) == [1, 1, 1, 2]
    if commit:  # (a checkout without git records none)
        assert sorted(len(g.runs) for g in collect(runs, same_code=(commit[:7], "fffffff")).groups) == [1, 1, 3]


def _run_metrics(metrics: dict) -> dict:
    """What a run measured: every train/ and test/ metric and the per-iteration history."""
    history = [{k: v for k, v in row.items()} for row in metrics["iterations"]]
    return {**{k: v for k, v in metrics.items() if k.startswith(("train/", "test/"))}, "iterations": history}


def test_same_seed_gives_identical_metrics_with_a_cold_or_a_warm_cache(tmp_path):
    cfg = _cfg("safety=hard", "seed=1", "env.init=unsafe", cache=tmp_path / "cache")
    cold = train(cfg, tmp_path / "cold")
    warm = train(cfg, tmp_path / "warm")
    assert _run_metrics(cold) == _run_metrics(warm)
    assert cold["train/intervention_rate"] > 0  # the layer acted, so the model mattered


def _first_batch(seed: int, cache: Path, run_dir: Path):
    from torchrl.collectors import Collector

    from safe_torchrl.trainer import Trainer

    trainer = Trainer(_cfg("safety=hard", f"seed={seed}", cache=cache), run_dir)  # cold cache: the fit runs here
    collector = Collector(trainer.env, trainer.policy, frames_per_batch=trainer.frames_per_batch,
                          total_frames=trainer.frames_per_batch)
    batch = next(iter(collector))
    collector.shutdown()
    return batch


def test_different_seeds_give_different_resets_and_noise_with_a_cold_cache(tmp_path):
    from safe_torchrl import keys

    one = _first_batch(1, tmp_path / "cache1", tmp_path / "r1")
    two = _first_batch(2, tmp_path / "cache2", tmp_path / "r2")
    again = _first_batch(1, tmp_path / "cache1", tmp_path / "r1b")  # warm now
    assert not torch.equal(one.get(keys.OBSERVATION)[:, 0], two.get(keys.OBSERVATION)[:, 0])
    assert not torch.equal(one.get(keys.EXPLORATION_NOISE), two.get(keys.EXPLORATION_NOISE))
    for key in (keys.OBSERVATION, keys.EXPLORATION_NOISE, keys.ACTION):
        assert torch.equal(one.get(key), again.get(key)), key


def test_the_fit_leaves_every_global_stream_as_it_found_it(tmp_path):
    from safe_torchrl.builders import constraint_model
    from safe_torchrl.seeding import get_rng_state, seed_everything

    cfg = _cfg("safety=soft", cache=tmp_path / "cache")
    seed_everything(5)
    before = get_rng_state()
    constraint_model(cfg)  # cold: collects D and fits
    constraint_model(cfg)  # warm: loads (builds a model, whose init draws)
    after = get_rng_state()
    assert torch.equal(before["torch"], after["torch"])
    assert torch.equal(before["vmas"][0], after["vmas"][0]) and before["vmas"][2] == after["vmas"][2]
    assert before["random"] == after["random"]
    assert all(np.array_equal(a, b) for a, b in zip(before["numpy"][1:2], after["numpy"][1:2]))


def test_periodic_test_metrics_are_logged_at_frame_steps_and_leave_training_unchanged(tmp_path):
    """test_every=1: a test row in every iteration, logged at the collected-frame count; the
    hyperparameters logged once; the training metrics equal a run without periodic tests."""
    import csv

    with_tests = train(_cfg("safety=soft", "env.init=unsafe", "test_every=1", cache=tmp_path / "cache"),
                       tmp_path / "a")
    without = train(_cfg("safety=soft", "env.init=unsafe", "test_every=0", cache=tmp_path / "cache"),
                    tmp_path / "b")
    rows = with_tests["iterations"]
    assert all("test/reward_mean" in row and row["test/episodes"] == 4 for row in rows)
    assert not any("test/reward_mean" in row for row in without["iterations"])
    assert [{k: v for k, v in row.items() if not k.startswith("test/")} for row in rows] == without["iterations"]
    assert {k: v for k, v in with_tests.items() if k.startswith(("train/", "test/"))} == \
        {k: v for k, v in without.items() if k.startswith(("train/", "test/"))}
    scalars = next((tmp_path / "a" / "log").rglob("test/reward_mean.csv")).read_text().splitlines()
    steps = [int(float(line.split(",")[0])) for line in scalars if line.strip()]
    assert steps == [row["frames"] for row in rows] and steps[0] == 4 * 20
    assert list((tmp_path / "a" / "log").rglob("hparams*")), "log_hparams wrote nothing"


def test_default_periodic_test_runs_four_times(tmp_path):
    metrics = train(_cfg("safety=none", "episodes=32", cache=tmp_path / "cache"), tmp_path / "run")
    assert sum("test/reward_mean" in row for row in metrics["iterations"]) == 4


def test_run_figures_name_the_run_and_smooth_the_reward():
    from safe_torchrl.plots import moving_average
    from safe_torchrl.trainer import run_title

    title = run_title(_cfg("safety=hard", "env.init=unsafe", "seed=7"))
    assert title == "UI, hard MADDPG, seed 7 (experiment=smoke)"
    assert moving_average([1.0, 3.0, 5.0, 7.0], 3) == [1.0, 2.0, 3.0, 5.0]


def test_the_smoke_preset_shows_the_layer_working(tmp_path):
    """In seconds: hard and soft differ from none and from each other, and the layer acts."""
    runs = {s: train(_cfg(f"safety={s}", cache=tmp_path / "cache"), tmp_path / s) for s in ("none", "hard", "soft")}
    assert runs["none"]["train/intervention_rate"] == 0
    for s in ("hard", "soft"):
        assert runs[s]["train/intervention_rate"] > 0 and runs[s]["test/intervention_rate"] > 0, s
    rewards = {s: runs[s]["train/reward_mean"] for s in runs}
    assert len(set(rewards.values())) == 3, rewards


def test_a_tensorboard_run_writes_scalars_that_tensorboards_own_reader_reads_back(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    metrics = train(_cfg("safety=soft", "logger=tensorboard", cache=tmp_path / "cache"), tmp_path / "run")
    assert list((tmp_path / "run" / "log").glob("events.out.tfevents.*"))  # (log_hparams adds a sub-run beside it)
    reader = EventAccumulator(str(tmp_path / "run" / "log"))
    reader.Reload()
    rewards = reader.Scalars("train/reward_mean")
    history = metrics["iterations"]
    assert [e.step for e in rewards] == [row["frames"] for row in history]
    assert [e.value for e in rewards] == pytest.approx([row["train/reward_mean"] for row in history], rel=1e-6)
    assert "train/collisions_cumulative" in reader.Tags()["scalars"]


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="wandb is not installed (the wandb extra)")
def test_a_wandb_run_in_offline_mode_writes_its_files(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb"))
    train(_cfg("safety=none", "logger=wandb", cache=tmp_path / "cache"), tmp_path / "run")
    assert list((tmp_path / "wandb").rglob("*.wandb")) or list((tmp_path / "run").rglob("*.wandb"))


def test_the_config_reference_is_in_sync_with_the_schema():
    """docs/CONFIG.md is what `python -m safe_torchrl.config_reference` writes now, and names every key."""
    from safe_torchrl.config import ConfigSchema, flatten
    from safe_torchrl.config_reference import reference
    from omegaconf import OmegaConf

    text = reference()
    assert (ROOT / "docs" / "CONFIG.md").read_text() == text, (
        "docs/CONFIG.md is stale: run `python -m safe_torchrl.config_reference > docs/CONFIG.md`")
    for key in flatten(OmegaConf.to_container(OmegaConf.structured(ConfigSchema))):
        if not key.split(".")[-1].isdigit():
            assert f"| `{key}` |" in text, key
