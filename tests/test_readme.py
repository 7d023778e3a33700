"""The README's "in your own pipeline" snippet runs as written."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_pipeline_snippet_runs_as_written(capsys):
    text = README.read_text()
    section = text[text.index("## The safety layer in your own pipeline"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert re.search(r"model within 0.01: 0\.\d\d; layer changed \d+% of actions", out), out


def _readme_training_commands() -> list[list[str]]:
    """The overrides of every `.venv/bin/python train.py ...` line in the README (a sweep's first
    value of each list; Hydra's own and resume= overrides left out: they need no schema)."""
    import shlex

    commands = []
    for line in README.read_text().replace("\\\n", " ").splitlines():
        line = line.strip()
        if not line.startswith(".venv/bin/python train.py"):
            continue
        overrides = []
        for arg in shlex.split(line, comments=True)[2:]:
            key, _, value = arg.partition("=")
            if arg == "-m" or key.startswith(("hydra", "resume")):
                continue
            if "," in value and not value.startswith(("[", "{")):
                value = value.split(",")[0]
            overrides.append(f"{key}={value}")
        commands.append(overrides)
    return commands


def test_every_training_command_of_the_readme_is_a_valid_config():
    from test_train import _cfg

    from safe_torchrl.config import validate

    commands = _readme_training_commands()
    assert len(commands) >= 10
    for overrides in commands:
        validate(_cfg(*overrides))
