"""The safety layer as an env transform under on-policy MARL: MAPPO (ClipPPOLoss + GAE), 4 agents.

``SafetyTransform`` makes the layer part of the environment: the policy samples an
action, the env executes its projection. PPO's ratio and log-probabilities stay those
of the sampled action (the layer is just more dynamics), so nothing in the PPO loop
changes. What the env executed, and what the layer did, are in each step's
``("next", ...)``: ``("agents", "applied_action")``, ``("safety", "intervention")``.

    python examples/mappo_safety_transform.py [--quick] [--no-layer]
"""
import argparse

import torch
from torchrl.envs import InitTracker
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from safe_torchrl.constraints import CollisionAvoidance, count_collisions
from safe_torchrl.envs import make_env, per_agent_flags
from safe_torchrl.safety.data import collect_random_transitions
from safe_torchrl.safety.fit import fit_constraint_model
from safe_torchrl.safety.layer import SafetyLayer, SafetyTransform

N, OBS, ACT = 4, 4 + 2 + 2 * 3, 2  # SafeNavigation's observation for 4 agents: 12 values


def make_policy(env) -> ProbabilisticActor:
    net = nn.Sequential(
        MultiAgentMLP(n_agent_inputs=OBS, n_agent_outputs=2 * ACT, n_agents=N, centralized=False,
                      share_params=True, num_cells=[64, 64], activation_class=nn.Tanh),
        NormalParamExtractor())
    module = TensorDictModule(net, in_keys=[("agents", "observation")], out_keys=[("agents", "loc"), ("agents", "scale")])
    spec = env.full_action_spec[("agents", "action")]
    return ProbabilisticActor(module, spec=spec, in_keys=[("agents", "loc"), ("agents", "scale")],
                              out_keys=[("agents", "action")], distribution_class=TanhNormal,
                              distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
                              return_log_prob=True)


def make_critic() -> TensorDictModule:
    """MAPPO: each agent's value from the joint observation."""
    net = MultiAgentMLP(n_agent_inputs=OBS, n_agent_outputs=1, n_agents=N, centralized=True, share_params=True,
                        num_cells=[64, 64], activation_class=nn.Tanh)
    return TensorDictModule(net, in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few iterations (seconds, for CI)")
    parser.add_argument("--no-layer", action="store_true", help="the same loop without the safety layer")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    envs, steps, iterations = (32, 100, 3) if args.quick else (60, 100, 30)

    # The safety part: a constraint model for 4 agents (12 ordered pairs), the layer, the transform.
    constraint = CollisionAvoidance(N, margin=0.33, agent_radius=0.15)
    data = collect_random_transitions(make_env(50, n_agents=N, max_steps=100, seed=0),
                                      200 if args.quick else 1000, 100)
    model, _ = fit_constraint_model(data, constraint, drift=True, epochs=10 if args.quick else 20, lr=5e-3,
                                    progress=not args.quick)
    layer = SafetyLayer(model, constraint, soft=True, decay=0.5, error_margin=0.02)
    env = make_env(envs, n_agents=N, max_steps=steps, seed=1).append_transform(InitTracker())  # the policy reads is_init
    if not args.no_layer:
        env = env.append_transform(SafetyTransform(layer))

    # Plain TorchRL MAPPO from here on.
    policy, critic = make_policy(env), make_critic()
    loss = ClipPPOLoss(policy, critic, clip_epsilon=0.2, entropy_coeff=1e-3, normalize_advantage=False)
    loss.set_keys(reward=("agents", "reward"), action=("agents", "action"), value=("agents", "state_value"),
                  done=("agents", "done"), terminated=("agents", "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    collector = Collector(env, policy, frames_per_batch=envs * steps, total_frames=iterations * envs * steps)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(envs * steps), sampler=SamplerWithoutReplacement(),
                                    batch_size=400)
    collisions, interventions = 0, 0.0
    for i, batch in enumerate(collector):
        per_agent_flags(batch)  # the env's done flags beside the per-agent reward, where GAE and PPO read them
        collisions += int(count_collisions(batch.get(("next", "agents", "observation"))[..., :2], 0.15).sum())
        if not args.no_layer:
            interventions = (batch.get(("next", "safety", "intervention")) > 1e-6).float().mean().item()
        with torch.no_grad():
            loss.value_estimator(batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
        buffer.extend(batch.reshape(-1))
        for _ in range(2 if args.quick else 4):
            for _ in range(envs * steps // 400):
                out = loss(buffer.sample())
                optim.zero_grad()
                (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optim.step()
        print(f"iteration {i}: reward {batch.get(('next', 'agents', 'reward')).mean():.3f}, collision pair-steps "
              f"so far {collisions}" + ("" if args.no_layer else f", layer changed {interventions:.0%} of actions"))
    collector.shutdown()
    print(f"{'without' if args.no_layer else 'with'} the layer: {collisions} collision pair-steps in training")
    return collisions


if __name__ == "__main__":
    main()
