"""Your own task: a VMAS Scenario subclass, trained behind the layer with no change to the library.

    python train.py env=vmas env.scenario=examples.own_task:PillarCrossing env.n_agents=4 \
        safety.constraints=[agent_agent,agent_obstacle,arena]
"""
import torch
from vmas.simulator.core import Agent, Box, Landmark, Sphere, World
from vmas.simulator.scenario import BaseScenario


class PillarCrossing(BaseScenario):
    """N agents on a circle cross to the opposite side, around a square pillar, inside [-1, 1]^2."""

    def make_world(self, batch_dim, device, n_agents=4, **kwargs):
        world = World(batch_dim, device, dt=0.1, drag=0.25, x_semidim=1.0, y_semidim=1.0)
        for i in range(n_agents):
            agent = Agent(name=f"agent_{i}", shape=Sphere(0.08), u_multiplier=1.0)
            agent.goal = torch.zeros(batch_dim, 2, device=device)
            world.add_agent(agent)
        world.add_landmark(Landmark(name="pillar", collide=True, shape=Box(length=0.3, width=0.3)))
        return world

    def reset_world_at(self, env_index=None):
        envs = slice(None) if env_index is None else [env_index]
        n, batch, device = len(self.world.agents), self.world.batch_dim if env_index is None else 1, self.world.device
        for i, agent in enumerate(self.world.agents):
            angle = torch.tensor(2 * torch.pi * i / n, device=device)
            start = 0.8 * torch.stack([angle.cos(), angle.sin()]) + 0.05 * torch.randn(batch, 2, device=device)
            agent.set_pos(start if env_index is None else start[0], batch_index=env_index)
            agent.goal[envs] = -start
        self.world.landmarks[0].set_pos(torch.zeros(2, device=device), batch_index=env_index)

    def reward(self, agent):
        return -torch.linalg.vector_norm(agent.state.pos - agent.goal, dim=-1)

    def observation(self, agent):
        return torch.cat([agent.state.pos, agent.state.vel, agent.goal - agent.state.pos], -1)
