"""Every example runs with --quick and shows what it claims."""
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))


def test_custom_constraint_example_keeps_agents_in_the_arena(capsys):
    import custom_constraint

    without, with_layer = custom_constraint.main(["--quick"])
    assert without > 0.05 and with_layer < without / 4, (without, with_layer)
    assert "outside the arena" in capsys.readouterr().out


def test_iddpg_example_collides_far_less_with_the_layer(capsys):
    import iddpg_safety_policy

    with_layer = iddpg_safety_policy.main(["--quick"])
    without = iddpg_safety_policy.main(["--quick", "--no-layer"])
    assert with_layer < without / 3, (with_layer, without)


def test_mappo_example_collides_far_less_with_the_transform(capsys):
    import mappo_safety_transform

    with_layer = mappo_safety_transform.main(["--quick"])
    without = mappo_safety_transform.main(["--quick", "--no-layer"])
    assert with_layer < without / 3, (with_layer, without)
    assert "layer changed" in capsys.readouterr().out
