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
