"""Every example runs with --quick, shows what it claims, and prints the numbers examples/README.md quotes."""
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))
README = (EXAMPLES / "README.md").read_text()


def _quoted(script: str, text: str) -> None:
    """examples/README.md's row for ``script`` says ``text`` (the numbers this run printed)."""
    row = next(line for line in README.splitlines() if line.startswith(f"| `{script}` |"))
    assert text in row, f"examples/README.md is stale for {script}: the run gives '{text}', the row says: {row}"


def test_custom_constraint_example_keeps_agents_in_the_arena(capsys):
    import custom_constraint

    without, with_layer = custom_constraint.main(["--quick"])
    assert without > 0.05 and with_layer < without / 4, (without, with_layer)
    _quoted("custom_constraint.py", f"{with_layer:.1%} with the layer, {without:.1%} without")
    assert "outside the arena" in capsys.readouterr().out


def test_iddpg_example_collides_far_less_with_the_layer(capsys):
    import iddpg_safety_policy

    with_layer = iddpg_safety_policy.main(["--quick"])
    without = iddpg_safety_policy.main(["--quick", "--no-layer"])
    assert with_layer < without / 3, (with_layer, without)
    _quoted("iddpg_safety_policy.py", f"{with_layer} with the layer, {without} without")


def test_mappo_example_collides_far_less_with_the_transform(capsys):
    import mappo_safety_transform

    with_layer = mappo_safety_transform.main(["--quick"])
    without = mappo_safety_transform.main(["--quick", "--no-layer"])
    assert with_layer < without / 3, (with_layer, without)
    assert "layer changed" in capsys.readouterr().out
    _quoted("mappo_safety_transform.py", f"{with_layer} with the layer, {without} without")


def test_the_layer_on_a_plain_vmas_env_of_another_scenario(capsys):
    import vmas_discovery_plain_env

    with_layer = vmas_discovery_plain_env.main(["--quick"])
    without = vmas_discovery_plain_env.main(["--quick", "--no-layer"])
    assert without > 100 and with_layer < without / 10, (with_layer, without)
    _quoted("vmas_discovery_plain_env.py", f"{with_layer} with the layer, {without} without")


def test_the_examples_run_without_warnings_of_their_own():
    """No UserWarning or FutureWarning (e.g. TorchRL's about a policy's missing InitTracker); the
    suite's own filter hides FutureWarnings, so this test records every warning itself."""
    import warnings

    import mappo_safety_transform

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mappo_safety_transform.main(["--quick", "--no-layer"])
    ours = [w for w in caught if issubclass(w.category, (UserWarning, FutureWarning))]
    assert not ours, [str(w.message)[:200] for w in ours]
