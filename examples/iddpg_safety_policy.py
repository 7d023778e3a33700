"""The safety layer as a policy module in your own off-policy loop: independent DDPG, 5 agents.

Each agent has its own actor and a *local* critic Q_i(o_i, a_i) (no centralized
training: IDDPG, not MADDPG), trained with TorchRL's ``DDPGLoss``. The only safety
code is two lines: fit a constraint model for this env, and put ``SafetyLayer`` after
the exploration noise in the collector's policy. The collector then stores the safe
action under ``("agents", "action")`` (the raw one under ``("agents", "raw_action")``),
so the critic learns from what was executed.

    python examples/iddpg_safety_policy.py [--quick]
"""
import argparse

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import InitTracker
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from safe_torchrl.constraints import CollisionAvoidance, count_collisions
from safe_torchrl.envs import make_env, per_agent_flags
from safe_torchrl.exploration import OrnsteinUhlenbeckNoise
from safe_torchrl.algorithms.common import make_actor
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model
from safe_torchrl.safety.layer import SafetyLayer

N, OBS, ACT = 5, 4 + 2 + 2 * 4, 2  # SafeNavigation's observation for 5 agents: 14 values


def local_critic() -> TensorDictModule:
    """Q_i(o_i, a_i) for each agent, one network per agent."""
    class Critic(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = MultiAgentMLP(n_agent_inputs=OBS + ACT, n_agent_outputs=1, n_agents=N, centralized=False,
                                     share_params=False, num_cells=[64, 64], activation_class=nn.ReLU)

        def forward(self, observation, action):
            return self.net(torch.cat([observation, action], -1))

    return TensorDictModule(Critic(), in_keys=[("agents", "observation"), ("agents", "action")],
                            out_keys=[("agents", "state_action_value")])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few iterations (seconds, for CI)")
    parser.add_argument("--no-layer", action="store_true", help="the same loop without the safety layer")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    envs, steps, iterations = (16, 50, 3) if args.quick else (50, 100, 30)

    # The safety part: a constraint model for 5 agents (20 ordered pairs) and the layer.
    constraint = CollisionAvoidance(N, margin=0.33, agent_radius=0.15)
    data = collect_random_transitions(make_env(50, n_agents=N, max_steps=100, seed=0),
                                      200 if args.quick else 1000, 100)
    model, report = fit_constraint_model(data, constraint, drift=True, epochs=10 if args.quick else 20, lr=5e-3,
                                         progress=not args.quick)
    print(f"constraint model: next distance within 0.01 for {report.val_within_tol:.0%} of validation pairs")
    layer = SafetyLayer(model, constraint, soft=True, decay=0.5, error_margin=0.02)

    # Plain TorchRL from here on.
    env = make_env(envs, n_agents=N, max_steps=steps, init="safe", seed=1).append_transform(InitTracker())
    actor = make_actor(N, OBS, ACT, [64, 64])
    noise = OrnsteinUhlenbeckNoise(sigma_init=0.5, sigma_end=0.05, annealing_steps=iterations)
    policy = TensorDictSequential(actor, noise, *([] if args.no_layer else [layer]))
    loss = DDPGLoss(actor, local_critic(), delay_actor=True, delay_value=True)
    loss.set_keys(state_action_value=("agents", "state_action_value"), reward=("agents", "reward"),
                  done=("agents", "done"), terminated=("agents", "terminated"))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
    target = SoftUpdate(loss, tau=0.01)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(50_000), batch_size=256)
    collector = Collector(env, policy, frames_per_batch=envs * steps, total_frames=iterations * envs * steps)
    collisions = 0
    for i, batch in enumerate(collector):
        collisions += int(count_collisions(batch.get(("next", "agents", "observation"))[..., :2], 0.15).sum())
        buffer.extend(per_agent_flags(batch.reshape(-1)))  # DDPGLoss reads done flags per agent
        for _ in range(10 if args.quick else 50):
            losses = loss(buffer.sample())
            optim.zero_grad()
            (losses["loss_actor"] + losses["loss_value"]).backward()
            optim.step()
            target.step()
        noise.anneal(i + 1)
        print(f"iteration {i}: reward {batch.get(('next', 'agents', 'reward')).mean():.3f}, "
              f"collision pair-steps so far {collisions}")
    collector.shutdown()
    print(f"{'without' if args.no_layer else 'with'} the layer: {collisions} collision pair-steps in training")
    return collisions


if __name__ == "__main__":
    main()
