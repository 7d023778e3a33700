"""The safety layer on a VMAS scenario this project did not write: ``discovery``, through TorchRL's
plain ``VmasEnv`` (no ``safe_torchrl.envs``), 4 agents.

What the layer needs from an env, and where it is here:

- per-agent observations ``("agents", "observation")`` [*B, N, d] that start with the agent's
  position (``CollisionAvoidance(position_slice=slice(0, 2))``, the default) and, for the pairwise
  model, its velocity next (discovery: position, velocity, then lidar);
- the action the fit learns from: a plain VMAS env reports none, so the data set uses the random
  action itself (``collect_random_transitions(..., action_key=("agents", "action"))``);
- the scale: discovery's agents have radius 0.05 (collision below 0.1 between centres) and move up
  to ~0.1 per step, so the margin is 0.1 plus a step's worth of closing; ``decay`` 0.5 lets a pair
  close half its remaining gap to the margin per step.

The policy drives every agent towards the team's centroid (a rendezvous: they collide constantly
without the layer). With ``SafetyTransform`` the env executes the projected action.

    python examples/vmas_discovery_plain_env.py [--quick] [--no-layer]
"""
import argparse

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.libs.vmas import VmasEnv

from safe_torchrl.constraints import CollisionAvoidance, count_collisions
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model
from safe_torchrl.safety.layer import SafetyLayer, SafetyTransform

N = 4
RADIUS = 0.05  # discovery's agent_radius
MARGIN = 0.15  # the collision distance 2 * 0.05, plus about a step of closing speed


def rendezvous_policy() -> TensorDictModule:
    """Each agent heads for the centroid of the team at full speed (positions: observation[..., :2])."""
    def towards_centroid(observation):
        position = observation[..., :2]
        direction = position.mean(-2, keepdim=True) - position
        return (4 * direction).clamp(-1, 1)

    return TensorDictModule(towards_centroid, in_keys=[("agents", "observation")], out_keys=[("agents", "action")])


def make(num_envs: int, seed: int, max_steps: int) -> VmasEnv:
    return VmasEnv("discovery", num_envs=num_envs, n_agents=N, continuous_actions=True, max_steps=max_steps,
                   seed=seed)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small data set and fit (seconds, for CI)")
    parser.add_argument("--no-layer", action="store_true", help="the same rollout without the layer")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    episodes, epochs = (64, 10) if args.quick else (400, 40)

    constraint = CollisionAvoidance(N, margin=MARGIN, agent_radius=RADIUS)
    env = make(32, seed=0, max_steps=50)
    if not args.no_layer:
        data = collect_random_transitions(env, episodes, 50, action_key=("agents", "action"))
        model, report = fit_constraint_model(data, constraint, kind="pairwise", drift=True, epochs=epochs, lr=2e-3,
                                             progress=False)
        print(f"constraint model: {len(data.state)} transitions, {report.val_within_tol:.1%} of validation "
              "predictions within tolerance")
        # The box comes from the env's action spec ([-1, 1] here) under SafetyTransform.
        layer = SafetyLayer(model, constraint, soft=True, decay=0.5, error_margin=0.01)
        env = env.append_transform(SafetyTransform(layer))
    rollout = env.rollout(50, rendezvous_policy(), break_when_any_done=False)
    collisions = int(count_collisions(rollout.get(("next", "agents", "observation"))[..., :2], RADIUS).sum())
    label = "without the layer" if args.no_layer else "with the layer"
    print(f"{collisions} collision pair-steps {label} (32 episodes of 50 steps, rendezvous policy)")
    if not args.no_layer:
        changed = (rollout.get(("next", "safety", "intervention")) > 1e-6).float().mean()
        print(f"the layer changed the action on {changed:.1%} of steps")
    return collisions


if __name__ == "__main__":
    main()
