"""safe_torchrl.evaluate rebuilds a saved run and reproduces its test phase; the video is drawn."""
import json

import pytest
from PIL import Image

from safe_torchrl.evaluate import evaluate, main
from safe_torchrl.trainer import train
from test_train import _cfg


@pytest.fixture(scope="module")
def soft_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    metrics = train(_cfg("safety=soft", "env.init=unsafe", "safety.margin=0.6", cache=root / "cache"), root / "run")
    return root / "run", metrics


def test_evaluate_reproduces_the_runs_test_metrics_and_writes_eval_json(soft_run):
    run, metrics = soft_run
    results = evaluate(run)
    for key, value in metrics.items():
        if key.startswith("test/"):
            assert results[key] == value, key
    stored = json.loads((run / "eval.json").read_text())
    assert stored["test/collisions_total"] == metrics["test/collisions_total"] and stored["safety"] == "soft"
    assert stored["test/intervention_rate"] > 0


def test_evaluate_under_another_layer_and_with_a_video(soft_run):
    run, metrics = soft_run
    none = evaluate(run, safety="none", episodes=3)
    assert none["safety"] == "none" and none["test/episodes"] == 3 and none["test/intervention_rate"] == 0
    assert main([str(run), "--safety", "hard", "--episodes", "2", "--video", "--video-episodes", "1"]) == 0
    gif = Image.open(run / "eval.gif")
    assert gif.n_frames == 20 and gif.size[0] > 100  # one smoke episode, 20 steps (under MAX_FRAMES: each drawn)
    assert json.loads((run / "eval.json").read_text())["safety"] == "hard"
    assert main([str(run), "--episodes", "2", "--video", "--video-episodes", "2", "--video-stride", "3"]) == 0
    assert Image.open(run / "eval.gif").n_frames == 2 * 8  # steps 0, 3, ..., 18 and the last (19), per episode


def test_evaluate_refuses_what_is_not_a_run_or_a_missing_device(soft_run, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a run directory"):  # NotARun
        evaluate(tmp_path)
    with pytest.raises(ValueError, match="device"):
        evaluate(soft_run[0], device="cuda:7")
