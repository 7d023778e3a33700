"""VMAS ``navigation`` with the paper's settings, and the two case studies.

``SafeNavigation`` subclasses VMAS's navigation scenario (same task: each agent
drives to its own goal, agents collide physically) and changes what the paper
fixes: agent radius 0.15, control authority x5 with a speed cap of 0.2, a
per-agent reward of minus the L1 distance to the own goal minus 0.2 per agent in
collision, the observation of the paper (no lidar), an episode that ends when
every agent is within 0.02 of its goal, safe initialization (pairs >= 0.51 apart)
or unsafe initialization (no separation check), and an optional exogenous
disturbance added to the executed action.

The env is :func:`safe_torchrl.envs.tasks.make_vmas_env`'s, as for every task: time-outs
are truncations, and :class:`~safe_torchrl.envs.world.WorldState` adds the world's state
and the executed action (after the disturbance, in action units) to every step.
``terminated`` means every agent is within ``goal_tolerance`` of its goal.
"""
from __future__ import annotations

import torch
from torchrl.envs import TransformedEnv
from vmas.scenarios import navigation
from vmas.simulator.core import Agent, Landmark, Sphere, World
from vmas.simulator.utils import ScenarioUtils

from safe_torchrl import keys
from safe_torchrl.config import as_str

INITS = ("safe", "unsafe")
OBSERVATIONS = ("paper", "nearest")


class SafeNavigation(navigation.Scenario):
    """VMAS navigation with the paper's dynamics, reward, observation and case studies.

    Observation of agent i (``observation="paper"``, 4 + 2 + 2(N-1) values): position,
    velocity, own goal relative to the agent, the other agents' positions relative to the
    agent. ``observation="nearest"`` (4 + 5k values, k = ``observe_k``, for any team size):
    velocity, own goal relative to the agent, and for each of its k nearest others (nearest
    first) the relative position, the relative velocity and a 1, zeros where fewer than k
    others exist. No absolute position: a deployment at another team size grows the arena.
    """

    def make_world(self, batch_dim: int, device: torch.device, **kwargs) -> World:
        self.n_agents = kwargs.pop("n_agents", 3)
        self.agent_radius = kwargs.pop("agent_radius", 0.15)
        self.u_multiplier = kwargs.pop("u_multiplier", 5.0)
        self.max_speed = kwargs.pop("max_speed", 0.2)
        self.collision_penalty = kwargs.pop("collision_penalty", 0.2)
        self.goal_tolerance = kwargs.pop("goal_tolerance", 0.02)
        self.init = kwargs.pop("init", "safe")
        self.safe_separation = kwargs.pop("safe_separation", 0.51)
        self.goal_separation = kwargs.pop("goal_separation", 0.0)
        self.disturbance = kwargs.pop("disturbance", 0.0)
        self.spawn_half_width = kwargs.pop("spawn_half_width", 1.0)
        self.u_range = kwargs.pop("u_range", 1.0)  # the action box [-u_range, u_range] per dimension
        self.observation_mode = kwargs.pop("observation", "paper")
        self.observe_k = kwargs.pop("observe_k", 4)
        ScenarioUtils.check_kwargs_consumed(kwargs)
        if self.observation_mode not in OBSERVATIONS or self.observe_k < 1:
            raise ValueError(f"SafeNavigation: observation={self.observation_mode!r}, observe_k={self.observe_k}; "
                             f"choose one of {OBSERVATIONS} and observe_k >= 1.")
        if self.n_agents < 2:
            raise ValueError(f"SafeNavigation: n_agents={self.n_agents}; at least 2 agents are needed.")
        if self.init not in INITS:
            raise ValueError(f"SafeNavigation: init={self.init!r}; choose one of {INITS}.")
        if self.disturbance < 0:
            raise ValueError(f"SafeNavigation: disturbance={self.disturbance}; it must be >= 0.")
        # Attributes navigation's rendering reads.
        self.plot_grid, self.comms_range = False, 0

        # One substep of dt 0.1 with drag 0.25 is exactly the particle env's integrator.
        world = World(batch_dim, device, dt=0.1, substeps=1, drag=0.25)
        for i in range(self.n_agents):
            agent = Agent(
                name=f"agent_{i}",
                collide=True,
                shape=Sphere(radius=self.agent_radius),
                u_multiplier=self.u_multiplier,
                u_range=self.u_range,
                max_speed=self.max_speed,
                render_action=True,
            )
            world.add_agent(agent)
            agent.goal = Landmark(name=f"goal_{i}", collide=False, color=agent.color)
            world.add_landmark(agent.goal)
        self._index = {id(agent): i for i, agent in enumerate(world.agents)}
        self._nearest = None  # every agent's nearest-k observation, computed at agent 0's call
        return world

    def reset_world_at(self, env_index: int | None = None):
        box = (-self.spawn_half_width, self.spawn_half_width)
        separation = self.safe_separation if self.init == "safe" else 0.0
        if separation > 0:
            ScenarioUtils.spawn_entities_randomly(self.world.agents, self.world, env_index, separation, box, box)
        batch = self.world.batch_dim if env_index is None else 1
        for agent in self.world.agents:
            if separation == 0:
                agent.set_pos(self._uniform(batch), batch_index=env_index)
            if self.goal_separation == 0:
                agent.goal.set_pos(self._uniform(batch), batch_index=env_index)
        if self.goal_separation > 0:  # the authors' code: goals at least 0.51 apart, so no two goals overlap
            goals = [agent.goal for agent in self.world.agents]
            ScenarioUtils.spawn_entities_randomly(goals, self.world, env_index, self.goal_separation, box, box)

    def _uniform(self, batch: int) -> torch.Tensor:
        u = torch.rand(batch, self.world.dim_p, device=self.world.device)
        pos = (2 * u - 1) * self.spawn_half_width
        return pos.squeeze(0) if batch == 1 else pos

    def process_action(self, agent: Agent):
        if self.disturbance > 0:
            noise = 2 * torch.rand_like(agent.action.u) - 1
            agent.action.u = agent.action.u + noise * self.disturbance * self.u_multiplier

    def _centre_distances(self, agent: Agent) -> torch.Tensor:
        others = [a.state.pos for a in self.world.agents if a is not agent]
        return torch.linalg.vector_norm(torch.stack(others, 1) - agent.state.pos[:, None], dim=-1)

    def reward(self, agent: Agent) -> torch.Tensor:
        goal_l1 = (agent.state.pos - agent.goal.state.pos).abs().sum(-1)
        in_collision = (self._centre_distances(agent) < 2 * self.agent_radius).sum(-1)
        return -goal_l1 - self.collision_penalty * in_collision

    def observation(self, agent: Agent) -> torch.Tensor:
        goal = agent.goal.state.pos - agent.state.pos
        if self.observation_mode == "nearest":
            index = self._index[id(agent)]
            if index == 0 or self._nearest is None:  # VMAS asks every agent in order after each step and reset
                self._nearest = self._nearest_neighbours()
            return torch.cat([agent.state.vel, goal, self._nearest[:, index]], dim=-1)
        others = [a.state.pos - agent.state.pos for a in self.world.agents if a is not agent]
        return torch.cat([agent.state.pos, agent.state.vel, goal, *others], dim=-1)

    def _nearest_neighbours(self, chunk: int = 128) -> torch.Tensor:
        """[B, N, 5k]: each agent's k nearest others' relative position and velocity and a 1 (zeros
        where fewer exist), over chunks of agents (no [B, N, N] tensor at once)."""
        pos = torch.stack([a.state.pos for a in self.world.agents], 1)  # [B, N, 2]
        vel = torch.stack([a.state.vel for a in self.world.agents], 1)
        batch, n = pos.shape[:2]
        k = min(self.observe_k, n - 1)
        out = []
        for start in range(0, n, chunk):
            rel_pos = pos[:, None] - pos[:, start:start + chunk, None]  # [B, c, N, 2]
            distance = torch.linalg.vector_norm(rel_pos, dim=-1)
            own = torch.arange(start, min(start + chunk, n), device=pos.device)
            distance[:, torch.arange(len(own)), own] = torch.inf
            nearest = distance.topk(k, dim=-1, largest=False).indices[..., None].expand(-1, -1, -1, 2)  # [B, c, k, 2]
            rel_vel = vel[:, None] - vel[:, start:start + chunk, None]
            seen = torch.cat([rel_pos.gather(2, nearest), rel_vel.gather(2, nearest),
                              pos.new_ones(*nearest.shape[:3], 1)], -1)  # [B, c, k, 5]
            out.append(torch.nn.functional.pad(seen, (0, 0, 0, self.observe_k - k)).flatten(2))
        return torch.cat(out, 1)

    def done(self) -> torch.Tensor:
        at_goal = [
            torch.linalg.vector_norm(a.state.pos - a.goal.state.pos, dim=-1) < self.goal_tolerance
            for a in self.world.agents
        ]
        return torch.stack(at_goal, -1).all(-1)

    def info(self, agent: Agent) -> dict:
        return {}  # the executed action comes from WorldState, as for every task


def make_env(
    num_envs: int = 1,
    *,
    n_agents: int = 3,
    init: str = "safe",
    disturbance: float = 0.0,
    max_steps: int = 300,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    agent_radius: float = 0.15,
    u_multiplier: float = 5.0,
    max_speed: float = 0.2,
    collision_penalty: float = 0.2,
    goal_tolerance: float = 0.02,
    safe_separation: float = 0.51,
    goal_separation: float = 0.0,
    spawn_half_width: float | None = None,
    observation: str = "paper",
    observe_k: int = 4,
) -> TransformedEnv:
    """TorchRL ``VmasEnv`` on :class:`SafeNavigation`, ``num_envs`` vectorized, with a
    ``StepCounter`` that truncates episodes at ``max_steps`` and ``WorldState``
    (:func:`safe_torchrl.envs.tasks.make_vmas_env`).

    ``init`` is ``"safe"`` or ``"unsafe"`` (the UI case study); ``disturbance=d``
    adds i.i.d. uniform noise in [-d, d] to every executed action dimension every
    step, after the safety layer and past the action bounds (the ED case study).
    All agents form the group ``"agents"``; actions are bounded to [-1, 1].
    ``("next", "terminated")`` means every agent reached its goal;
    ``("next", "truncated")`` means the horizon; ``("next", "done")`` is either.
    Agents and goals are placed in [-w, w]^2, ``w = spawn_half_width``; None:
    :func:`arena_half_width`, the paper's density for any ``n_agents``. Goals are uniform, or at
    least ``goal_separation`` apart when it is > 0 (the authors' code: 0.51).
    """
    from safe_torchrl.envs.tasks import make_vmas_env

    return make_vmas_env(
        SafeNavigation(), num_envs, max_steps=max_steps, device=device, seed=seed, n_agents=n_agents,
        init=init,
        disturbance=disturbance,
        agent_radius=agent_radius,
        u_multiplier=u_multiplier,
        max_speed=max_speed,
        collision_penalty=collision_penalty,
        goal_tolerance=goal_tolerance,
        safe_separation=safe_separation,
        goal_separation=goal_separation,
        spawn_half_width=arena_half_width(n_agents) if spawn_half_width is None else spawn_half_width,
        observation=observation, observe_k=observe_k,
    )


def make_env_kwargs(env_cfg) -> dict:
    """:func:`make_env` keyword arguments from a config's ``env`` group (without num_envs, device,
    seed and max_steps)."""
    init = env_cfg.init
    return {
        "n_agents": env_cfg.n_agents, "init": str(getattr(init, "value", init)),
        "disturbance": float(env_cfg.disturbance), "agent_radius": env_cfg.agent_radius,
        "u_multiplier": env_cfg.u_multiplier, "max_speed": env_cfg.max_speed,
        "collision_penalty": env_cfg.collision_penalty, "goal_tolerance": env_cfg.goal_tolerance,
        "safe_separation": env_cfg.safe_separation, "goal_separation": float(env_cfg.get("goal_separation", 0.0)),
        "spawn_half_width": env_cfg.spawn_half_width,
        "observation": as_str(env_cfg.get("observation", "paper")),
        "observe_k": int(env_cfg.get("observe_k", 4)),
    }


def arena_half_width(n_agents: int) -> float:
    """The half width of the square that keeps the paper's density (3 agents in [-1, 1]^2) for
    ``n_agents``: 1.0 * sqrt(n_agents / 3). (At the paper's size, 20 agents with its 0.51 safe
    separation do not fit: VMAS's placement would search forever.)"""
    return 1.0 if n_agents == 3 else (n_agents / 3) ** 0.5



def per_agent_flags(batch):
    """Copy the env's ``("next", "done")`` and ``("next", "terminated")`` [*B, 1] to every agent,
    ``("next", "agents", flag)`` [*B, N, 1], beside the per-agent reward: where TorchRL's losses
    (DDPG, PPO, their value estimators) read them in a multi-agent batch. Returns ``batch``."""
    shape = batch.get(("next", *keys.REWARD)).shape
    for flag in ("done", "terminated"):
        batch.set(("next", keys.AGENTS, flag), batch.get(("next", flag)).unsqueeze(-2).expand(shape))
    return batch

