"""The benchmarks print their tables and leave the tracked docs alone unless told --write."""
from safe_torchrl.bench import constraint_model, projection


def test_benchmarks_write_docs_only_with_write(tmp_path, monkeypatch, capsys):
    target = tmp_path / "BENCHMARKS.md"
    monkeypatch.setattr(projection, "BENCHMARKS_MD", target)
    monkeypatch.setattr(projection, "SECTIONS", [lambda args: ("A section", "| a |\n|---|\n| 1 |")])
    projection.main([])
    assert "## A section" in capsys.readouterr().out and not target.exists()
    projection.main(["--write"])
    assert "## A section" in target.read_text()


def test_constraint_model_bench_prints_and_writes_only_with_write(tmp_path, capsys):
    out = tmp_path / "cm.md"
    args = ["--episodes", "4", "--steps", "5", "--epochs", "1", "--num-envs", "4", "--out", str(out)]
    constraint_model.main(args)
    assert "val MSE" in capsys.readouterr().out and not out.exists()
    constraint_model.main([*args, "--write"])
    assert out.read_text().startswith("# Constraint model")


def test_stage_timer_counts_exclusive_time_and_restores_the_functions():
    """A stage's time excludes its timed callees; after restore() the functions are the originals."""
    import time

    import safe_torchrl.safety.projection as projection_module
    from safe_torchrl.bench.profile import StageTimer

    original = projection_module.clip_to_box
    stages = [("outer", ["safe_torchrl.safety.projection:_solve_unsafe_only"]),
              ("inner", ["safe_torchrl.safety.projection:clip_to_box"])]
    timer = StageTimer(stages)
    try:
        assert projection_module.clip_to_box is not original
        import torch

        from safe_torchrl.safety import project
        a = torch.tensor([[2.0, 0.0]]); G = torch.tensor([[[1.0, 0.0]]]); h = torch.tensor([[0.5]])
        start = time.perf_counter()
        project(a, G, h, soft=False, low=-1.0, high=1.0)
        total = time.perf_counter() - start
    finally:
        timer.restore()
    assert projection_module.clip_to_box is original
    assert 0 < timer.seconds["inner"] and 0 < timer.seconds["outer"]
    assert timer.seconds["inner"] + timer.seconds["outer"] <= total


def test_fit_speed_bench_runs_small_and_writes_only_with_write(tmp_path, monkeypatch, capsys):
    from safe_torchrl.bench import fit_speed

    target = tmp_path / "BENCHMARKS.md"
    monkeypatch.setattr(projection, "BENCHMARKS_MD", target)
    fit_speed.main(["--episodes", "8", "--epochs", "2"])
    out = capsys.readouterr().out
    assert "## Constraint-model fit" in out and "val_within_tol" in out and not target.exists()


def test_recorded_bench_records_a_real_run_and_replays_it_with_the_same_answers(tmp_path):
    """``bench.recorded``: the calls of a smoke run reach the solver (unsafe instances only) and
    replaying them gives the recorded run's answers under every option set."""
    import torch

    from safe_torchrl.bench.recorded import VARIANTS, record_calls, replay
    from safe_torchrl.safety.solvers.options import SolverOptions

    calls = record_calls("give_way", "soft", 8, 0, tmp_path / "cache", tmp_path / "run",
                         extra=("experiment=smoke", "env.max_steps=30"))
    assert calls and all(c["G"].shape[1] == 18 and c["soft"] for c in calls)  # give_way: 2 + 8 wall + 8 octagon rows
    seconds, answers, counts = replay(calls, SolverOptions())
    assert seconds > 0 and int(counts.sum()) == sum(c["action"].shape[0] for c in calls)
    for kwargs in VARIANTS.values():
        _, other, _ = replay(calls, SolverOptions(**kwargs))
        assert all(torch.equal(a, b) and torch.equal(s, t) for (a, s), (b, t) in zip(other, answers))


def test_gpu_bench_runs_with_the_cuda_path_forced_on_the_cpu(tmp_path, monkeypatch, capsys):
    """``bench.gpu --device cpu``: every variant steps the env and the table has a row per policy."""
    from safe_torchrl.bench import gpu

    target = tmp_path / "BENCHMARKS.md"
    monkeypatch.setattr(projection, "BENCHMARKS_MD", target)
    monkeypatch.setattr(gpu, "_ms_per_step", lambda env, policy, steps, device: (
        env.rollout(2, policy=policy, break_when_any_done=False), 1.0)[1])  # 2 steps: a check, not a timing
    gpu.main(["--device", "cpu", "--quick", "--reps", "1"])
    out = capsys.readouterr().out
    assert "## The layer's step on CUDA" in out and not target.exists()
    assert "| goal-seeking, noise | unsafe | 100 |" in out and "| untrained actor | safe | 100 |" in out
