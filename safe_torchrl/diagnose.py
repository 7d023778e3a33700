"""Why a finished run's test episodes still collide: replay its test phase and ask the layer.

    python -m safe_torchrl.diagnose <run dir> [--noise SIGMA] [--json out.json]

Rebuilds the env, actor and safety layer from the run's ``metrics.json`` config and
saved weights, replays the test phase exactly (same seed, same streams, so the
collision count equals the run's ``test/collisions_total``), and sorts every new
contact (an unordered pair at >= 2 * radius that is closer after the step) by its
cause at the step before. ``--noise SIGMA`` replays the training condition instead:
OU exploration noise of that sigma before the layer (and a stochastic actor sampling),
on the test phase's streams.

- ``contact_force``: at the step before, an agent of the pair touched another agent or moved
  faster than its own control can make it go (its top speed, from the world's constants): a
  collision's push, which no row models and no action in one step can undo (VMAS simple_spread's
  overlapping starts throw agents at 5-9x their top speed into a third);
- ``infeasible``: the hard QP had no solution and its fallback (``safety.infeasible``) went through;
- ``slack``: the soft QP chose to break one of the pair's rows (slack > 1e-6);
- ``disturbance``: the layer's action kept the predicted distance at contact or above,
  but with the executed (disturbed) action the model itself predicts contact;
- ``model_error``: the rows held for the action that was executed, and the pair reached
  contact anyway: the constraint model's prediction was wrong by more than the gap.

It also prints the model's prediction error for pairs near the margin, the number a
``safety.error_margin`` should cover.

The obstacle and arena rows' contacts (an agent's body reaching an entity or a wall, per
(agent, entity) as ``test/collisions/<kind>/*`` counts them) are sorted the same way, under
the kind's name, with one cause more before the others: ``no_row``, the agent had no row
for that entity (it was not among its ``safety.obstacle_k`` nearest segments).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from safe_torchrl.atomic import atomic_write, check_writable
from safe_torchrl import keys
from safe_torchrl.builders import build_constraint
from safe_torchrl.constraints import ordered_pairs, pairwise_distances
from safe_torchrl.envs.tasks import task_geometry
from safe_torchrl.envs.world import top_speed
from safe_torchrl.errors import SafeTorchRLError
from safe_torchrl.evaluate import NotARun, load_run
from safe_torchrl.metrics import first_episode_mask
from safe_torchrl.obstacles import STATIC_KINDS
from safe_torchrl.trainer import evaluation_rollout

CAUSES = ("contact_force", "infeasible", "slack", "disturbance", "model_error")
STATIC_CAUSES = ("no_row", *CAUSES)
SLACK_TOL = 1e-6


@torch.no_grad()
def diagnose(run_dir: str | Path, noise: float | None = None) -> dict:
    run_dir = Path(run_dir)
    if noise is not None and not (math.isfinite(noise) and noise > 0):
        raise ValueError(f"diagnose: --noise {noise}; give the exploration noise's sigma, a value > 0")
    cfg, actor, layer = load_run(run_dir)
    constraint = build_constraint(cfg)
    if constraint.neighbours or constraint.unordered:  # refused before the replay, which takes minutes
        raise ValueError(f"diagnose: {run_dir} has neighbour or unordered rows; diagnose sorts contacts by the "
                         "rows of every ordered pair (safety.neighbours at its default)")
    rollout = evaluation_rollout(cfg, actor, layer, noise=noise)
    result = {"run": str(run_dir), "noise": noise, **sort_pair_contacts(cfg, rollout, layer, constraint)}
    if layer is not None:
        offset = 0 if layer.constraint is None else layer.constraint.num_constraints
        for static, model in zip(layer.static_constraints, layer.static_models):
            result[static.kind] = sort_static_contacts(cfg, rollout, static, model, offset)
            offset += static.num_constraints
    return result


def sort_pair_contacts(cfg, rollout, layer, constraint) -> dict:
    """The agent-agent contacts of ``rollout`` by cause (the module docstring)."""
    obs = rollout[keys.OBSERVATION]
    state, next_state = rollout[keys.AGENT_STATE], rollout["next", *keys.AGENT_STATE]
    distance, next_distance = pairwise_distances(state[..., :2]), pairwise_distances(next_state[..., :2])
    n = state.shape[-2]
    i, j = ordered_pairs(n)
    upper = (i < j).nonzero().squeeze(-1)  # each unordered pair once: its (i < j) row
    geometry = task_geometry(cfg.env)
    radii = torch.tensor(geometry.radii)
    contact = (radii[i] + radii[j])[upper]  # per unordered pair
    counted = first_episode_mask(rollout)[..., None]  # each env's first episode, as the test phase counts
    entering = (distance[..., upper] >= contact) & (next_distance[..., upper] < contact) & counted  # [B, T, P]
    result = {"test_collisions_total": int(((next_distance[..., upper] < contact) & counted).sum()),
              "new_contacts": int(entering.sum())}
    if layer is None or layer.model is None:
        return result  # no layer (or no agent-agent rows), no cause to sort by
    source = obs if layer.model.kind == "per_pair" else state
    per_agent = source.reshape(-1, *source.shape[-2:])
    flat_state = state.reshape(-1, *state.shape[-2:])
    g, drift = layer.model.sensitivities(per_agent, constraint.rows(flat_state))
    g, drift = g.reshape(*obs.shape[:2], *g.shape[1:]), drift.reshape(*obs.shape[:2], -1)
    signal = constraint.signal(state)

    def predicted_distance(action):  # the model's c(x') for the joint action, as a distance
        return -(signal + drift + torch.einsum("btkn,btn->btk", g, action.reshape(*action.shape[:2], -1)))

    safe_pred = predicted_distance(rollout[keys.ACTION])
    executed_pred = predicted_distance(rollout["next", *keys.EXECUTED_ACTION])
    slack = rollout[keys.SLACK][..., : constraint.num_constraints]  # the agent-agent rows come first
    # A pair's two rows (i, j) and (j, i): the cause counts if either row shows it.
    row = {(a, b): k for k, (a, b) in enumerate(zip(i.tolist(), j.tolist()))}
    partner = torch.tensor([row[(b, a)] for a, b in zip(i.tolist(), j.tolist())])[upper]
    both = lambda x, reduce: reduce(x[..., upper], x[..., partner])  # noqa: E731
    infeasible = rollout[keys.INFEASIBLE][..., None].expand_as(entering)
    slacked = both(slack, torch.maximum) > SLACK_TOL
    disturbed = (both(safe_pred, torch.minimum) >= contact) & (both(executed_pred, torch.minimum) < contact)
    pushed = pushed_agents(state, geometry)
    sorted_already = torch.zeros_like(entering)
    for cause, mask in (("contact_force", pushed[..., i[upper]] | pushed[..., j[upper]]), ("infeasible", infeasible),
                        ("slack", slacked), ("disturbance", disturbed)):
        result[cause] = int((entering & mask & ~sorted_already).sum())  # each contact: the first cause that applies
        sorted_already |= mask
    result["model_error"] = result["new_contacts"] - sum(result[c] for c in CAUSES[:-1])
    near = distance < constraint.margin + 0.1
    error = (executed_pred - next_distance)[near]
    if error.numel():
        result["prediction_error_near_margin"] = {
            "pairs": int(error.numel()), "mean": float(error.mean()), "std": float(error.std()),
            "overestimate_p99": float(error.quantile(0.99)), "overestimate_max": float(error.max())}
    return result


def sort_static_contacts(cfg, rollout, static, model, offset: int, within: float | None = None) -> dict:
    """The contacts of one static kind's bodies in ``rollout`` (a layer's [E, T] rollout) by cause;
    ``offset``: where the kind's rows start in the layer's slack. ``within``: count an agent in
    when its clearance is below this instead of its radius (the margin: the rows' breaches)."""
    flat = lambda x: None if x is None else x.reshape(-1, *x.shape[2:])  # noqa: E731  [B, T, ...] -> [BT, ...]
    geometry = task_geometry(cfg.env)
    radii = torch.tensor(geometry.radii) if within is None else torch.full((len(geometry.radii),), float(within))
    state, next_state = flat(rollout[keys.AGENT_STATE]), flat(rollout["next", *keys.AGENT_STATE])
    segments, next_segments = flat(rollout.get(keys.SEGMENTS, None)), flat(rollout.get(("next", *keys.SEGMENTS), None))
    entity = torch.tensor(geometry.segment_entity) if static.kind == "agent_obstacle" else None
    before = static.contacts(state, segments, radii, entity)  # [BT, N * E]
    after = static.contacts(next_state, next_segments, radii, entity)
    counted = flat(first_episode_mask(rollout)).reshape(-1, 1)
    entering = ~before & after & counted
    rows = static.rows(state, segments)
    batch, n = state.shape[0], state.shape[1]
    entities = before.shape[-1] // n
    row_entity = rows.segment if entity is None else entity[rows.segment]  # [BT, K]
    column = rows.agent * entities + row_entity  # each row's (agent, entity) in the contacts' layout

    def per_contact(mask):  # [BT, K] -> [BT, N * E]: the mask holds for one of that (agent, entity)'s rows
        return torch.zeros_like(before, dtype=torch.uint8).scatter_reduce(1, column, mask.to(torch.uint8), "amax").bool()

    frames, signal = model.frames(static, state, segments, rows), static.signal(state, segments, rows)
    joint = lambda key: flat(rollout.get(key)).reshape(batch, -1)  # noqa: E731
    safe_clearance = -model.predict(frames, signal, joint(keys.ACTION))
    executed_clearance = -model.predict(frames, signal, joint(("next", *keys.EXECUTED_ACTION)))
    contact = radii[rows.agent]  # [K]: a row's agent is in at clearance < this
    slack = flat(rollout[keys.SLACK])[:, offset: offset + static.num_constraints]
    infeasible = flat(rollout[keys.INFEASIBLE]).reshape(-1, 1).expand_as(entering)
    pushed = pushed_agents(state, geometry).repeat_interleave(entities, -1)  # [BT, N * E]
    causes = {"no_row": ~per_contact(torch.ones_like(slack, dtype=torch.bool)), "contact_force": pushed,
              "infeasible": infeasible,
              "slack": per_contact(slack > SLACK_TOL),
              "disturbance": per_contact((safe_clearance >= contact) & (executed_clearance < contact))}
    result = {"test_collisions_total": int((after & counted).sum()), "new_contacts": int(entering.sum())}
    sorted_already = torch.zeros_like(entering)
    for cause, mask in causes.items():  # each contact gets the first cause that applies
        result[cause] = int((entering & mask & ~sorted_already).sum())
        sorted_already |= mask
    result["model_error"] = result["new_contacts"] - sum(result[c] for c in STATIC_CAUSES[:-1])
    clearance = static.clearances(state, segments)[0]
    next_clearance = static.clearances(next_state, next_segments)[0]
    pick = lambda c: c[torch.arange(batch)[:, None], rows.agent.expand(batch, -1), rows.segment]  # noqa: E731
    near = (pick(clearance) < static.margin + 0.1) & counted
    error = (executed_clearance - pick(next_clearance))[near]
    if error.numel():
        result["prediction_error_near_margin"] = {
            "rows": int(error.numel()), "mean": float(error.mean()), "std": float(error.std()),
            "overestimate_p99": float(error.quantile(0.99)), "overestimate_max": float(error.max())}
    return result


def pushed_agents(state: torch.Tensor, geometry) -> torch.Tensor:
    """[*B, N] bool: the agents a contact force moves at this step: touching another agent, or
    faster than their own control can make them go (:func:`~safe_torchrl.envs.world.top_speed`,
    with 0.1% for rounding), having been pushed at an earlier step."""
    radii = torch.tensor(geometry.radii, dtype=state.dtype)
    gap = torch.cdist(state[..., :2], state[..., :2]) - (radii[:, None] + radii[None, :])
    gap = gap + torch.diag(torch.full_like(radii, float("inf")))  # an agent does not touch itself
    top = torch.tensor([float("inf") if (v := top_speed(geometry, a)) is None else v
                        for a in range(geometry.n_agents)], dtype=state.dtype)
    return (gap < 0).any(-1) | (state[..., 2:4].norm(dim=-1) > top * 1.001)


def _line(r: dict, unit: str, causes) -> str:
    err = r.get("prediction_error_near_margin", {})
    return (f"{r['test_collisions_total']} {unit}, {r['new_contacts']} new contacts: "
            + ", ".join(f"{c} {r[c]}" for c in causes if c in r)
            + (f"; prediction error near the margin: std {err['std']:.4f}, over-estimate p99 "
               f"{err['overestimate_p99']:.4f}, max {err['overestimate_max']:.4f}" if err else ""))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (with metrics.json and weights)")
    parser.add_argument("--noise", type=float, help="replay with OU exploration noise of this sigma before the "
                        "layer (the training condition); default: the test phase, without noise")
    parser.add_argument("--json", type=Path, help="also write the results to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    missing = [str(run) for run in args.runs if not (run / "metrics.json").is_file()]
    try:  # before any rollout: every input is a run, the output can be written
        if missing:
            raise NotARun(f"not a run directory (no metrics.json): {', '.join(missing)}")
        if args.noise is not None and not (math.isfinite(args.noise) and args.noise > 0):
            raise ValueError(f"--noise {args.noise}: give the exploration noise's sigma, a value > 0")
        if args.json:
            check_writable(args.json)
    except (SafeTorchRLError, OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    results, failures, code = [], [], 2
    for run in args.runs:  # a damaged or unfinished run: one line, and the others are still diagnosed
        try:
            results.append(diagnose(run, noise=args.noise))
        except (SafeTorchRLError, ValueError) as error:
            failures.append(f"error: {error}")
    for r in results:
        print(f"{r['run']}" + (f" (noise sigma {r['noise']})" if r["noise"] else "") + ": "
              + _line(r, "collision pair-steps", CAUSES))
        for kind in (k for k in STATIC_KINDS if k in r):
            print(f"  {kind}: " + _line(r[kind], "contact-steps", STATIC_CAUSES))
    if args.json:
        try:
            atomic_write(args.json, lambda f: f.write(json.dumps(results, indent=2)), binary=False)
        except OSError as error:  # a disk that filled during the rollouts: the results are printed above
            failures.append(f"error: {error}")
            code = 3
    for line in failures:
        print(line, file=sys.stderr)
    return code if failures else 0


if __name__ == "__main__":
    sys.exit(main())
