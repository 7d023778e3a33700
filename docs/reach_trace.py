"""Where a deployed team's agents stop: distance to goal and speed, step by step, with and without the layer.

    python docs/reach_trace.py RUN [--n-agents 8] [--envs 4] [--steps 299] [--set safety.error_margin=0.05]

docs/RESULTS.md ("Train small, deploy large") uses it to tell why the end-of-episode reach rate
(within env.goal_tolerance at the last step) stays near 0 while GCBF+'s finish rate is ~98%:
the run is deployed as ``evaluate --n-agents`` deploys it (deterministic actors, the run's test
seed), once with its soft layer and once without, and the script prints the quantiles of the
agents' distance to their goals at the last step before any reset, and one agent's distance and
speed every 20 steps. ``--steps`` stays below the episode's length, so no env resets midway.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_torchrl.builders import build_env
from safe_torchrl.envs.world import vmas_environment
from safe_torchrl.evaluate import _settings, deploy_loaded, load_run
from safe_torchrl.seeding import test_seed


def trace(run: Path, n_agents: int, envs: int, steps: int, layer_on: bool, settings: dict) -> dict:
    cfg, actor, layer = deploy_loaded(*load_run(run, strategy="soft", layer_settings=settings), n_agents, envs)
    env = build_env(cfg, num_envs=envs, seed=test_seed(cfg.seed), device="cpu")
    agents = vmas_environment(env).world.agents
    distance, speed = [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(steps):
            actor(td)
            if layer_on:
                layer(td)
            _, td = env.step_and_maybe_reset(td)
            distance.append(torch.stack([torch.linalg.vector_norm(a.state.pos - a.goal.state.pos, dim=-1)
                                         for a in agents], -1))
            speed.append(torch.stack([torch.linalg.vector_norm(a.state.vel, dim=-1) for a in agents], -1))
    env.close()
    return {"distance": torch.stack(distance), "speed": torch.stack(speed)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run")
    parser.add_argument("--n-agents", type=int, default=8)
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--steps", type=int, default=299)
    parser.add_argument("--set", action="append", default=[], metavar="safety.KEY=VALUE")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    quantiles = torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9])
    for layer_on in (True, False):
        t = trace(Path(args.run), args.n_agents, args.envs, args.steps, layer_on, _settings(args.set))
        d, v = t["distance"], t["speed"]
        print(f"{'soft layer' if layer_on else 'no layer'}: distance to goal at step {args.steps}, quantiles "
              f"{[round(x, 3) for x in torch.quantile(d[-1].flatten(), quantiles).tolist()]}; closest over the "
              f"episode, median {d.min(0).values.median():.3f}; speed at the end, median {v[-1].median():.4f}")
        print(f"  agent 0 of env 0, every 20 steps: distance {[round(x, 3) for x in d[::20, 0, 0].tolist()]}")
        print(f"  speed {[round(x, 3) for x in v[::20, 0, 0].tolist()]}")


if __name__ == "__main__":
    main()
