"""A constraint set of your own: keep every agent inside the arena it starts in, |x|, |y| <= 1.

What a new task needs is a ``ConstraintSignals``: the signals c_j(x) the layer keeps
below a bound C, computed from the agents' observations. Everything else (the data
set D, the fit of the sensitivity networks, the QP layer) works unchanged.

    python examples/custom_constraint.py [--quick]
"""
import argparse

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_torchrl import keys
from safe_torchrl.envs import make_env
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model
from safe_torchrl.safety.layer import SafetyLayer


class Arena:
    """c(x) = (x_i, -x_i, y_i, -y_i) for every agent i (K = 4N), bound C = half_width."""

    def __init__(self, n_agents: int, half_width: float = 1.0):
        self.n_agents, self.half_width = n_agents, half_width
        self.num_constraints = 4 * n_agents

    def signal(self, observation: torch.Tensor) -> torch.Tensor:
        position = observation[..., :2]  # SafeNavigation's observation starts with the position
        return torch.cat([position, -position], -1).flatten(-2)  # [*B, N * 4]

    @property
    def bound(self) -> float:
        return self.half_width

    def positions(self, observation: torch.Tensor) -> torch.Tensor:
        return observation[..., :2]


def outside(rollout, half_width: float) -> float:
    """Share of agent-steps more than 0.01 outside the arena."""
    position = rollout["next", "agents", "observation"][..., :2]
    return (position.abs() > half_width + 0.01).any(-1).float().mean().item()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small data set and fit (seconds, for CI)")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    n = 3
    arena = Arena(n)
    # 1. Data set D from a uniform-random policy, and the fit: the same calls as for collisions.
    episodes, epochs = (160, 8) if args.quick else (400, 20)
    data = collect_random_transitions(make_env(40, n_agents=n, max_steps=100, seed=0), episodes, 100)
    model, report = fit_constraint_model(data, arena, drift=True, epochs=epochs, lr=5e-3, progress=not args.quick)
    print(f"fitted {arena.num_constraints} sensitivity networks; next signal within 0.01: {report.val_within_tol:.2f}")
    # 2. A policy that wants to leave the arena: full throttle towards the +x wall ...
    def towards_the_wall(observation):
        return torch.zeros_like(observation[..., :2]) + torch.tensor([1.0, 0.0])

    actor = TensorDictModule(towards_the_wall, in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])
    wants_out = TensorDictSequential(actor)
    # 3. ... and the same policy behind the layer (soft: always an answer, even for agents spawned outside).
    layer = SafetyLayer(model, arena, soft=True, decay=0.5, error_margin=0.02)  # our soft rows
    safe = TensorDictSequential(actor, layer)
    steps = 30 if args.quick else 100
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        free = make_env(20, n_agents=n, max_steps=steps, seed=1).rollout(steps, wants_out)
        kept = make_env(20, n_agents=n, max_steps=steps, seed=1).rollout(steps, safe)
    print(f"agent-steps outside the arena: {outside(free, arena.half_width):.1%} without the layer, "
          f"{outside(kept, arena.half_width):.1%} with it")
    return outside(free, arena.half_width), outside(kept, arena.half_width)


if __name__ == "__main__":
    main()
