"""safe_torchrl.diagnose replays a saved run's test phase exactly and sorts its new contacts by cause."""
import json

import pytest

from safe_torchrl.diagnose import CAUSES, STATIC_CAUSES, diagnose, main
from test_train import _cfg
from safe_torchrl.trainer import train


@pytest.mark.parametrize("strategy", ["none", "soft"])
def test_diagnose_replays_the_runs_test_phase(strategy, tmp_path):
    overrides = [f"safety={strategy}", "env.init=unsafe", "safety.margin=0.6", "test_episodes=16"]
    metrics = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "run")
    result = diagnose(tmp_path / "run")
    assert result["test_collisions_total"] == metrics["test/collisions_total"] > 0  # the same episodes
    if strategy == "soft":
        assert result["new_contacts"] == sum(result[c] for c in CAUSES)
        assert result["prediction_error_near_margin"]["pairs"] > 0
    assert main([str(tmp_path / "run"), "--json", str(tmp_path / "d.json")]) == 0
    assert json.loads((tmp_path / "d.json").read_text())[0]["new_contacts"] == result["new_contacts"]


def test_diagnose_sorts_a_static_kind_s_contacts_and_replays_the_training_noise(tmp_path):
    """give_way with a soft layer that barely resists (rho 1, no buffer beyond contact): under the
    training noise the wall contacts come, each sorted once, and slack is among the causes."""
    overrides = ["env=give_way", "safety=soft", "safety.rho=1", "safety.obstacle_margin=0.16", "test_episodes=16"]
    metrics = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "run")
    replay = diagnose(tmp_path / "run")["agent_obstacle"]
    assert replay["test_collisions_total"] == metrics["test/collisions/agent_obstacle/total"]
    noisy = diagnose(tmp_path / "run", noise=1.0)
    walls = noisy["agent_obstacle"]
    assert noisy["noise"] == 1.0 and walls["new_contacts"] > 0
    assert walls["new_contacts"] == sum(walls[c] for c in STATIC_CAUSES) and walls["slack"] > 0
    assert main([str(tmp_path / "run"), "--noise", "-1"]) == 2  # refused before any replay
