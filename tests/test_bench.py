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
