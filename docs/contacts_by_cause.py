"""Sort the contacts of one collection rollout by cause (docs/NOTES.md, "give_way's wall contacts").

    .venv/bin/python docs/contacts_by_cause.py [key=value ...]      e.g. env=give_way safety=hard seed=0

Builds a run's parts from the overrides (the constraint models are fitted, or taken from the
cache), rolls the collection policy out once (the untrained actor with the first iteration's
exploration noise: ``env.num_envs`` envs for ``env.max_steps`` steps) and prints the new contacts
of every kind with rows by cause, as ``safe_torchrl.diagnose`` sorts a run's test phase, and for
the static kinds also the margin breaches (a clearance going below the margin - 1e-3).
"""
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_torchrl.builders import build_constraint, build_parts
from safe_torchrl.config import register_configs, validate
from safe_torchrl.diagnose import CAUSES, STATIC_CAUSES, sort_pair_contacts, sort_static_contacts
from safe_torchrl.seeding import seed_everything

register_configs()
with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base=None):
    cfg = compose("config", overrides=["threads=1", "progress=false", *sys.argv[1:]])
validate(cfg)
torch.set_num_threads(1)
seed_everything(cfg.seed)
parts = build_parts(cfg)
layer = parts.safety.layer
with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
    rollout = parts.env.rollout(cfg.env.max_steps, parts.policy, break_when_any_done=False)


def line(name, result, causes):
    print(f"{name}: {result['new_contacts']} {({c: result[c] for c in causes if result.get(c)})}")


if layer.constraint is not None:
    line("agent_agent new contacts", sort_pair_contacts(cfg, rollout, layer, build_constraint(cfg)), CAUSES)
offset = 0 if layer.constraint is None else layer.constraint.num_constraints
for static, model in zip(layer.static_constraints, layer.static_models):
    for name, within in (("new contacts", None), ("margin breaches", static.margin - 1e-3)):
        line(f"{static.kind} {name}", sort_static_contacts(cfg, rollout, static, model, offset, within=within),
             STATIC_CAUSES)
    offset += static.num_constraints
