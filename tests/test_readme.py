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
