"""Why a finished run's test episodes still collide: replay its test phase and ask the layer.

    python -m safe_torchrl.diagnose <run dir> [--json out.json]

Rebuilds the env, actor and safety layer from the run's ``metrics.json`` config and
saved weights, replays the test phase exactly (same seed, same streams, so the
collision count equals the run's ``test/collisions_total``), and sorts every new
contact (an unordered pair at >= 2 * radius that is closer after the step) by its
cause at the step before:

- ``infeasible``: the hard QP had no solution and its fallback (``safety.infeasible``) went through;
- ``slack``: the soft QP chose to break one of the pair's rows (slack > 1e-6);
- ``disturbance``: the layer's action kept the predicted distance at contact or above,
  but with the executed (disturbed) action the model itself predicts contact;
- ``model_error``: the rows held for the action that was executed, and the pair reached
  contact anyway: the constraint model's prediction was wrong by more than the gap.

It also prints the model's prediction error for pairs near the margin, the number a
``safety.error_margin`` should cover.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from safe_torchrl.atomic import atomic_write, check_writable
from safe_torchrl import keys
from safe_torchrl.builders import build_constraint
from safe_torchrl.constraints import ordered_pairs, pairwise_distances
from safe_torchrl.envs.tasks import task_geometry
from safe_torchrl.errors import SafeTorchRLError
from safe_torchrl.evaluate import NotARun, load_run
from safe_torchrl.metrics import first_episode_mask
from safe_torchrl.trainer import evaluation_rollout

CAUSES = ("infeasible", "slack", "disturbance", "model_error")
SLACK_TOL = 1e-6


@torch.no_grad()
def diagnose(run_dir: str | Path) -> dict:
    run_dir = Path(run_dir)
    cfg, actor, layer = load_run(run_dir)
    constraint = build_constraint(cfg)
    if constraint.neighbours or constraint.unordered:  # refused before the replay, which takes minutes
        raise ValueError(f"diagnose: {run_dir} has neighbour or unordered rows; diagnose sorts contacts by the "
                         "rows of every ordered pair (safety.neighbours at its default)")
    rollout = evaluation_rollout(cfg, actor, layer)
    radii = torch.tensor(task_geometry(cfg.env).radii)
    obs = rollout[keys.OBSERVATION]
    state, next_state = rollout[keys.AGENT_STATE], rollout["next", *keys.AGENT_STATE]
    distance, next_distance = pairwise_distances(state[..., :2]), pairwise_distances(next_state[..., :2])
    n = state.shape[-2]
    i, j = ordered_pairs(n)
    upper = (i < j).nonzero().squeeze(-1)  # each unordered pair once: its (i < j) row
    contact = (radii[i] + radii[j])[upper]  # per unordered pair
    counted = first_episode_mask(rollout)[..., None]  # each env's first episode, as the test phase counts
    entering = (distance[..., upper] >= contact) & (next_distance[..., upper] < contact) & counted  # [B, T, P]
    result = {"run": str(run_dir),
              "test_collisions_total": int(((next_distance[..., upper] < contact) & counted).sum()),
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
    for cause, mask in (("infeasible", infeasible), ("slack", slacked & ~infeasible),
                        ("disturbance", disturbed & ~slacked & ~infeasible)):
        result[cause] = int((entering & mask).sum())  # each contact gets the first cause that applies
    result["model_error"] = result["new_contacts"] - sum(result[c] for c in CAUSES[:3])
    near = distance < constraint.margin + 0.1
    error = (executed_pred - next_distance)[near]
    if error.numel():
        result["prediction_error_near_margin"] = {
            "pairs": int(error.numel()), "mean": float(error.mean()), "std": float(error.std()),
            "overestimate_p99": float(error.quantile(0.99)), "overestimate_max": float(error.max())}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (with metrics.json and weights)")
    parser.add_argument("--json", type=Path, help="also write the results to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    missing = [str(run) for run in args.runs if not (run / "metrics.json").is_file()]
    try:  # before any rollout: every input is a run, the output can be written
        if missing:
            raise NotARun(f"not a run directory (no metrics.json): {', '.join(missing)}")
        if args.json:
            check_writable(args.json)
    except (SafeTorchRLError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    results, failures = [], []
    for run in args.runs:  # a damaged or unfinished run: one line, and the others are still diagnosed
        try:
            results.append(diagnose(run))
        except (SafeTorchRLError, ValueError) as error:
            failures.append(f"error: {error}")
    for r in results:
        err = r.get("prediction_error_near_margin", {})
        print(f"{r['run']}: {r['test_collisions_total']} collision pair-steps, {r['new_contacts']} new contacts: "
              + ", ".join(f"{c} {r[c]}" for c in CAUSES if c in r)
              + (f"; prediction error near the margin: std {err['std']:.4f}, over-estimate p99 "
                 f"{err['overestimate_p99']:.4f}, max {err['overestimate_max']:.4f}" if err else ""))
    if args.json:
        atomic_write(args.json, lambda f: f.write(json.dumps(results, indent=2)), binary=False)
    for line in failures:
        print(line, file=sys.stderr)
    return 2 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
