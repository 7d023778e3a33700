"""Sort the contacts of collection rollouts by cause (docs/NOTES.md, "give_way's wall contacts" and
"simple_spread's knock-on contacts").

    .venv/bin/python docs/contacts_by_cause.py [--rollouts R] [key=value ...]   e.g. env=give_way safety=hard seed=0

Builds a run's parts from the overrides (the constraint models are fitted, or taken from the
cache), rolls the collection policy out R times (default 1; the untrained actor with the first
iteration's exploration noise: ``env.num_envs`` envs for ``env.max_steps`` steps each) and prints
the new contacts of every kind with rows by cause, as ``safe_torchrl.diagnose`` sorts a run's test
phase, and for the static kinds also the margin breaches (a clearance going below the margin -
1e-3). For the agent-agent contacts a contact force caused, in a world where the action is a force
and nothing clamps speeds (VMAS simple_spread), it also counts those no action in the box could
have avoided: the transition's own next positions moved by the best action's change, dt^2 / m
times u_range * u_multiplier per unit of action, each agent pushing straight away from the other.
"""
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_torchrl import keys
from safe_torchrl.builders import build_constraint, build_parts
from safe_torchrl.config import register_configs, validate
from safe_torchrl.constraints import ordered_pairs
from safe_torchrl.diagnose import CAUSES, STATIC_CAUSES, pushed_agents, sort_pair_contacts, sort_static_contacts
from safe_torchrl.envs.tasks import task_geometry
from safe_torchrl.seeding import seed_everything

args = sys.argv[1:]
rollouts = 1
if args[:1] == ["--rollouts"]:
    rollouts, args = int(args[1]), args[2:]
register_configs()
with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base=None):
    cfg = compose("config", overrides=["threads=1", "progress=false", *args])
validate(cfg)
torch.set_num_threads(1)
seed_everything(cfg.seed)
parts = build_parts(cfg)
layer = parts.safety.layer
geometry = task_geometry(cfg.env)


def unavoidable(rollout) -> tuple[int, int]:
    """(contact-force pair contacts, of them unavoidable): see the module docstring."""
    state, after = rollout[keys.AGENT_STATE], rollout["next", *keys.AGENT_STATE]
    executed = rollout["next", *keys.EXECUTED_ACTION]
    radii = torch.tensor(geometry.radii)
    gain = (torch.tensor(geometry.u_range) * torch.tensor(geometry.u_multiplier) / torch.tensor(geometry.mass)
            * geometry.dt ** 2)  # [N]: a unit of action's displacement in one step
    i, j = ordered_pairs(state.shape[-2])
    pushed = pushed_agents(state, geometry)
    forced = unavoidable_count = 0
    for a, b in zip(i.tolist(), j.tolist()):
        if a > b:
            continue
        contact = radii[a] + radii[b]
        before = (state[..., a, :2] - state[..., b, :2]).norm(dim=-1)
        apart = after[..., a, :2] - after[..., b, :2]
        entering = (before >= contact) & (apart.norm(dim=-1) < contact) & (pushed[..., a] | pushed[..., b])
        away = torch.sign(apart)  # the box's corner that pushes a away from b
        best = apart + gain[a] * (away - executed[..., a, :]) + gain[b] * (away + executed[..., b, :])
        forced += int(entering.sum())
        unavoidable_count += int((entering & (best.norm(dim=-1) < contact)).sum())
    return forced, unavoidable_count


force_controlled = not any(geometry.velocity_control) and all(
    v is None for v in (*geometry.max_speed, *geometry.v_range))
totals: dict[str, dict[str, int]] = {}


def add(name, result, causes):
    mine = totals.setdefault(name, {})
    for c in ("new_contacts", *causes):
        mine[c] = mine.get(c, 0) + result.get(c, 0)


for _ in range(rollouts):
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        rollout = parts.env.rollout(cfg.env.max_steps, parts.policy, break_when_any_done=False)
    if layer.constraint is not None:
        add("agent_agent new contacts", sort_pair_contacts(cfg, rollout, layer, build_constraint(cfg)), CAUSES)
        if force_controlled:
            forced, never = unavoidable(rollout)
            add("agent_agent contact-force contacts", {"new_contacts": forced, "unavoidable": never}, ["unavoidable"])
    offset = 0 if layer.constraint is None else layer.constraint.num_constraints
    for static, model in zip(layer.static_constraints, layer.static_models):
        for name, within in (("new contacts", None), ("margin breaches", static.margin - 1e-3)):
            add(f"{static.kind} {name}", sort_static_contacts(cfg, rollout, static, model, offset, within=within),
                STATIC_CAUSES)
        offset += static.num_constraints
for name, result in totals.items():
    print(f"{name}: {result['new_contacts']} {({c: v for c, v in result.items() if c != 'new_contacts' and v})}")
