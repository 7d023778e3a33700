"""Any VMAS task through the pipeline: the presets, env=vmas on scenarios we do not ship, the
world's state, time-outs as truncations, constraint kinds and their collision counts."""
import json
import math

import pytest
import torch
from tensordict import TensorDict

from safe_torchrl import keys
from safe_torchrl.collisions import ContactCounter
from safe_torchrl.config import validate
from safe_torchrl.envs.tasks import build_task_env, constraint_margins, make_vmas_env, task_geometry
from safe_torchrl.envs.world import WorldGeometry, one_step_reach
from safe_torchrl.obstacles import StaticConstraint, nearest_points
from safe_torchrl.safety.static_model import StaticConstraintModel
from safe_torchrl.trainer import train
from test_checkpoint import _interrupted
from test_train import _cfg, _run_metrics

OWN_TASK = ["env=vmas", "env.scenario=examples.own_task:PillarCrossing", "env.n_agents=3",
            "safety.constraints=[agent_agent,agent_obstacle,arena]"]


@pytest.mark.parametrize("strategy", ["none", "hard", "soft"])
@pytest.mark.parametrize("task", ["give_way", "passage", "simple_spread"])
def test_every_preset_trains_without_and_with_each_layer(task, strategy, tmp_path):
    metrics = train(_cfg(f"env={task}", f"safety={strategy}", "env.max_steps=10", cache=tmp_path / "cache"),
                    tmp_path / "run")
    stored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert stored["status"] == "completed" and stored["train/episodes"] == 8 and stored["test/episodes"] == 4
    kinds = {"give_way": ["agent_agent", "agent_obstacle"], "passage": ["agent_agent", "agent_obstacle", "arena"],
             "simple_spread": ["agent_agent"]}[task]
    for phase in ("train", "test"):  # every kind the task has bodies for is counted, whatever the layer
        for kind in kinds:
            total, new, inherited = (metrics[f"{phase}/collisions/{kind}/{n}"] for n in ("total", "new", "inherited"))
            assert total == new + inherited and total >= 0
        assert metrics[f"{phase}/collisions_total"] == metrics[f"{phase}/collisions/agent_agent/total"]
    models = sorted(p.name for p in (tmp_path / "run").glob("constraint_model*.pt"))
    expected = [] if strategy == "none" else sorted(
        "constraint_model.pt" if k == "agent_agent" else f"constraint_model_{k}.pt" for k in kinds)
    assert models == expected


def test_a_scenario_of_your_own_trains_resumes_exactly_and_evaluates(tmp_path, monkeypatch):
    """examples/own_task.py (a VMAS Scenario subclass of ours) through env=vmas, with all three kinds
    of rows; a run cut mid-way and resumed equals the uninterrupted one (the scenario's goals are
    its own tensors, restored by the checkpoint)."""
    from safe_torchrl.evaluate import evaluate

    overrides = [*OWN_TASK, "safety=soft", "episodes=16"]
    full = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "full")
    _interrupted(tmp_path, monkeypatch, stop_at_update=3, overrides=overrides)
    resumed = train(_cfg(*overrides, cache=tmp_path / "cache"), tmp_path / "cut", resume=True)
    assert resumed["resumed_from_iteration"] == 2
    assert _run_metrics(resumed) == _run_metrics(full)
    assert "test/collisions/arena/new" in full and "test/collisions/agent_obstacle/new" in full
    result = evaluate(tmp_path / "full")
    assert result["test/collisions/agent_obstacle/total"] == full["test/collisions/agent_obstacle/total"]


@pytest.mark.parametrize("scenario, kwargs", [("give_way", {}), ("passage", {}), ("simple_spread", {}),
                                              ("wheel", {"n_agents": 3})])
def test_time_outs_are_truncations_on_every_task(scenario, kwargs):
    """A plain VmasEnv(max_steps=5) reports its horizon as terminated; every task env reports it as
    truncated (and done), never terminated, so a TD target bootstraps through time-outs."""
    from torchrl.envs.libs.vmas import VmasEnv

    plain = VmasEnv(scenario, num_envs=2, continuous_actions=True, max_steps=5, seed=0, **kwargs)
    assert plain.rollout(5, break_when_any_done=False)["next", "terminated"][:, -1].all()
    env = make_vmas_env(scenario, 2, max_steps=5, seed=0, **kwargs)
    rollout = env.rollout(7, break_when_any_done=False)
    truncated, terminated = rollout["next", "truncated"].squeeze(-1), rollout["next", "terminated"].squeeze(-1)
    assert truncated[:, 4].all() and not truncated[:, :4].any() and not terminated.any()
    assert torch.equal(rollout["next", "done"].squeeze(-1), truncated | terminated)


def test_world_state_is_the_simulator_s_own_and_the_executed_action_is_in_policy_units():
    env = make_vmas_env("give_way", 2, max_steps=5, seed=0)
    td = env.reset()
    world = env.base_env._env.world
    expected = torch.stack([torch.cat([a.state.pos, a.state.vel], -1) for a in world.agents], 1)
    assert torch.equal(td[keys.AGENT_STATE], expected)
    assert td[keys.SEGMENTS].shape == (2, 8, 4)  # give_way's 8 walls, each a Line
    # the floor: VMAS's Line of length 5 at (0, -0.2), rotation 0
    assert any(torch.allclose(s, torch.tensor([-2.5, -0.2, 2.5, -0.2])) for s in td[keys.SEGMENTS][0])
    # a velocity-controlled agent: the executed action is the controller's input, in [-1, 1] units of
    # its u_range (0.5), not the force the controller makes of it
    action = torch.tensor([[[0.2, 0.4], [0.6, -0.2]]]).expand(2, 2, 2).clone()
    out = env.step(td.set(keys.ACTION, action))
    torch.testing.assert_close(out["next", *keys.EXECUTED_ACTION], action)


def _geometry(**overrides) -> WorldGeometry:
    base = dict(radii=(0.1, 0.1, 0.2), entity_names=("box", "pillar"), segment_entity=(0, 0, 0, 0, 1),
                segment_thickness=(0.0, 0.0, 0.0, 0.0, 0.05), arena=(1.0, 1.0), dt=0.1, mass=(1.0,) * 3,
                drag=(0.25,) * 3, u_multiplier=(1.0,) * 3, u_range=(1.0,) * 3, max_speed=(None,) * 3,
                v_range=(None,) * 3)
    return WorldGeometry(**{**base, **overrides})


def test_collisions_per_kind_on_a_hand_built_world():
    """Three agents, a unit box [0, 1] x [-2, -1] and a pillar (a sphere of radius 0.05 at (-0.5, 0.5)),
    arena [-1, 1]^2: each contact placed by hand."""
    box = [(0, -2, 1, -2), (1, -2, 1, -1), (1, -1, 0, -1), (0, -1, 0, -2)]
    segments = torch.tensor([*box, (-0.5, 0.5, -0.5, 0.5)], dtype=torch.float32)
    counter = ContactCounter.of_world(_geometry())
    positions = torch.tensor([
        [(0.5, -0.95), (0.55, -0.8), (-0.5, 0.3)],  # 0 touches the box; 0, 1 touch (0.158 < 0.2); 2 the pillar
        [(0.0, 0.0), (0.5, 0.0), (0.85, 0.5)],  # nothing but agent 2 reaching past x = 1 (0.85 + 0.2 > 1)
    ])
    state = torch.cat([positions, torch.zeros(2, 3, 2)], -1)
    td = TensorDict({keys.AGENT_STATE: state, keys.SEGMENTS: segments.expand(2, -1, -1)}, batch_size=[2])
    contacts = counter(td)
    assert contacts["agent_agent"].tolist() == [[True, False, False], [False, False, False]]
    # per (agent, entity): (0, box), (0, pillar), (1, box), (1, pillar), (2, box), (2, pillar)
    assert contacts["agent_obstacle"].tolist() == [[True, False, False, False, False, True], [False] * 6]
    # per (agent, wall): walls y = -1, y = 1, x = -1, x = 1
    assert contacts["arena"][1].reshape(3, 4)[2].tolist() == [False, False, False, True]
    assert contacts["arena"][0].reshape(3, 4)[0].tolist() == [True, False, False, False]  # 0.95 + 0.1 > 1


def test_static_signal_is_minus_the_clearance_and_the_model_rows_act_on_their_agent_only():
    segments = torch.tensor([[[0.0, -1.0, 0.0, 1.0], [2.0, 0.0, 2.0, 0.0]]])  # a wall x = 0, a point (2, 0)
    state = torch.tensor([[[0.5, 3.0, 0.1, 0.0], [1.5, 0.0, 0.0, 0.2]]])  # agent 0 past the wall's end
    distance, _ = nearest_points(state[..., :2], segments)
    torch.testing.assert_close(distance, torch.tensor([[[math.hypot(0.5, 2.0), math.hypot(1.5, 3.0)],
                                                        [1.5, 0.5]]]))
    constraint = StaticConstraint("agent_obstacle", 2, 0.2, num_segments=2, k=1,
                                  thickness=torch.tensor([0.0, 0.25]))
    rows = constraint.rows(state, segments)
    assert rows.segment.tolist() == [[0, 1]]  # agent 1: the point at 0.5 - 0.25 is nearer than the wall
    torch.testing.assert_close(constraint.signal(state, segments, rows), torch.tensor([[-math.hypot(0.5, 2.0),
                                                                                       -0.25]]))
    model = StaticConstraintModel(hidden=8)
    g, drift = model.sensitivities(constraint, state, segments, rows)
    assert g.shape == (1, 2, 4) and torch.all(g[0, 0, 2:] == 0) and torch.all(g[0, 1, :2] == 0)
    action = torch.randn(1, 4)
    signal = constraint.signal(state, segments, rows)
    frames = model.frames(constraint, state, segments, rows)
    torch.testing.assert_close(model.predict(frames, signal, action),
                               signal + drift + torch.einsum("bkn,bn->bk", g, action))


def test_the_fitted_static_model_predicts_the_clearance_of_the_next_step():
    """Fitted on random-policy data of give_way's walls, the obstacle rows' model predicts c(x') with a
    tenth of the squared error of c(x') = c(x)."""
    from safe_torchrl.safety.data import collect_random_transitions
    from safe_torchrl.safety.fit import _signals, evaluate, fit_constraint_model

    env = make_vmas_env("give_way", 20, max_steps=50, seed=0)
    data = collect_random_transitions(env, 40, 50)
    geometry = task_geometry({"task": "vmas", "scenario": "give_way", "scenario_kwargs": {}, "max_steps": 50})
    constraint = StaticConstraint("agent_obstacle", 2, 0.185, num_segments=geometry.num_segments, k=2,
                                  thickness=torch.tensor(geometry.segment_thickness))
    model, _ = fit_constraint_model(data, constraint, kind="static", hidden=32, drift=True, lr=3e-3, epochs=30,
                                    batch_size=128, seed=0, val_fraction=0.0, progress=False)
    signal, next_signal = _signals(data, constraint)
    naive = (next_signal - signal).pow(2).mean()
    assert evaluate(model, data, constraint)[0].mean() < 0.1 * naive


def test_margins_follow_the_one_step_reach_rule_where_null():
    cfg = _cfg("env=give_way", "safety=soft")
    geometry = task_geometry(cfg.env)
    assert one_step_reach(geometry) == pytest.approx(0.5 * 0.05)  # v_range x dt
    assert constraint_margins(cfg) == pytest.approx({"agent_agent": 0.32 + 0.05, "agent_obstacle": 0.16 + 0.025})
    spread = _cfg("env=simple_spread", "safety=soft")
    assert constraint_margins(spread)["agent_agent"] == pytest.approx(0.30 + 2 * 0.4 * 0.1)  # terminal speed 0.4


@pytest.mark.parametrize("overrides, key, fix", [
    (["env=vmas", "env.scenario=no_such_scenario"], "env.scenario='no_such_scenario'", "Name a VMAS scenario"),
    (["env=give_way", "+env.scenario_kwargs.no_such_key=1"], "env.scenario_kwargs", "Remove the keys"),
    (["env=simple_spread", "safety.constraints=[agent_agent,agent_obstacle]"], "safety.constraints",
     "no static collidable entities"),
    (["env=simple_spread", "safety.constraints=[arena]"], "safety.constraints", "no world bounds"),
    (["env=give_way", "safety.obstacle_margin=0.1"], "safety.obstacle_margin=0.1", "set safety.obstacle_margin >= 0.16"),
    (["env=passage", "safety.margin=0.05"], "safety.margin=0.05", "set safety.margin >= 0.06666"),
    (["env=give_way", "env.agent_radius=0.2"], "env.agent_radius=0.2", "env.scenario_kwargs"),
    (["env.scenario=give_way"], "env.scenario='give_way'", "set env.task=vmas"),
    (["env=vmas"], "env.scenario=None", "needs a scenario"),
    (["env.observe_k=0"], "env.observe_k=0", "at least 1 neighbour"),
    (["env=give_way", "env.observation=nearest"], "env.observation", "it is a setting of navigation"),
])
def test_bad_task_settings_are_refused_at_start_up_by_name(overrides, key, fix):
    with pytest.raises(ValueError) as error:
        validate(_cfg(*overrides))
    assert key in str(error.value) and fix in str(error.value), str(error.value)


def test_navigation_overrides_reach_the_fit_and_a_vmas_task_keeps_its_own_settings():
    cfg = _cfg("env=simple_spread", "env.n_agents=4")
    env = build_task_env(cfg.env, num_envs=2, seed=0)
    assert env.full_action_spec[keys.ACTION].shape == (2, 4, 2)
    assert env.observation_spec[keys.OBSERVATION].shape[-1] == 4 + 2 * 4 + 2 * 3  # VMAS's own observation
    env.close()


def test_the_probe_finds_give_way_s_action_disc_and_only_there():
    assert task_geometry(_cfg("env=give_way").env).action_norm == pytest.approx(1.0)
    for task in ("passage", "simple_spread"):
        assert task_geometry(_cfg(f"env={task}").env).action_norm is None
    assert task_geometry(_cfg(*OWN_TASK).env).action_norm is None
    assert task_geometry(_cfg().env).action_norm is None  # navigation: the box


def test_on_give_way_the_env_executes_the_layer_s_action_unchanged(tmp_path):
    """give_way clamps each desired velocity to a disc: behind the layer the executed action
    (read from the simulator) is the layer's, also where the noisy raw action left the disc.
    (give_way also zeroes a desired velocity below its min_input_norm, 0.08 of v_range 0.5: a
    dead zone no QP can hold; there the agent executes 0, a stop.)"""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from safe_torchrl.builders import build_parts
    from safe_torchrl.seeding import seed_everything

    seed_everything(0)
    parts = build_parts(_cfg("env=give_way", "safety=soft", "env.num_envs=8", cache=tmp_path / "cache"))
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = parts.env.rollout(30, parts.policy, break_when_any_done=False)
    assert (torch.linalg.vector_norm(rollout[keys.RAW_ACTION], dim=-1) > 1.05).any()
    executed, safe = rollout["next", *keys.EXECUTED_ACTION], rollout[keys.ACTION]
    moving = torch.linalg.vector_norm(safe, dim=-1) >= 0.08 / 0.5 + 1e-5
    torch.testing.assert_close(executed[moving], safe[moving], atol=1e-5, rtol=0)
    assert (executed[~moving] == 0).all()


def test_the_static_rows_decay_is_capped_by_the_task_s_braking_share():
    from safe_torchrl.envs.tasks import static_rows_decay
    from safe_torchrl.envs.world import braking_share

    give_way = _cfg("env=give_way", "safety=soft")
    # the velocity controller's force clamp 1.1 (mass 1) sheds 1.1 * 0.05 of the top speed 0.5 per step
    assert braking_share(task_geometry(give_way.env)) == pytest.approx(1.1 * 0.05 / 0.5)
    assert static_rows_decay(give_way) == pytest.approx(0.11)
    assert static_rows_decay(_cfg("env=give_way", "safety=soft", "safety.static_decay=0.3")) == 0.3
    # drag 0.25 and the terminal speed of full force: 0.25 + 0.25; soft's decay 0.5 is kept
    assert braking_share(task_geometry(_cfg("env=passage").env)) == pytest.approx(0.5)
    assert static_rows_decay(_cfg("env=passage", "safety=hard")) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="safety.static_decay"):
        validate(_cfg("env=give_way", "safety.static_decay=0"))


def test_a_task_preset_sets_rho_and_a_safety_preset_that_names_rho_wins():
    assert _cfg("env=give_way", "safety=soft").safety.rho == 5000.0
    assert _cfg("env=give_way", "safety=paper_soft").safety.rho == 1000.0
    assert _cfg("safety=soft").safety.rho == 500.0
    assert _cfg("env=give_way", "safety=soft", "safety.rho=700").safety.rho == 700.0
