"""The simulator's own state, read from the VMAS world in one place for every scenario.

Constraints, collision counts and the pairwise model need each agent's position,
velocity and radius and the geometry of the static entities (walls, boxes, landmarks
that collide). Observations differ from scenario to scenario, so they are read from the
VMAS ``World`` instead, by :class:`WorldState`, a TorchRL transform that adds to every
reset and step:

- ``("agents", "state")`` [*B, N, 4]: position (2) and velocity (2) of each agent;
- ``("world", "segments")`` [*B, M, 4]: every static collidable entity as line segments
  (x1, y1, x2, y2): a ``Line`` is one, a ``Box`` four, a ``Sphere`` a point whose
  thickness is its radius (absent when the scenario has no such entity);
- ``("agents", "executed_action")`` [*B, N, m] (in ``next``): the action each agent
  executed, after the env's clamp and the scenario's ``process_action`` (a disturbance,
  a delay queue, a norm clamp), captured before the world step (a velocity controller
  then overwrites the agent's action with a force), in units of the agent's action range
  (``u_range`` is 1): the [-1, 1] box the policy acts in behind TorchRL's ``ActionScaling``
  (:func:`~safe_torchrl.envs.tasks.make_vmas_env`).

What does not change during a run (radii, which segment belongs to which entity, its
thickness, the arena's bounds, the integrator's constants) is :class:`WorldGeometry`,
read once by :func:`world_geometry`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, Transform
from vmas.simulator.core import Box, Line, Sphere

from safe_torchrl import keys

STATE_SIZE = 4  # position (2), velocity (2)


def vmas_environment(env: EnvBase):
    """The VMAS ``Environment`` under a (transformed) TorchRL ``VmasEnv``."""
    base = getattr(env, "base_env", env)
    vmas_env = getattr(base, "_env", None)
    if vmas_env is None or not hasattr(vmas_env, "world"):
        raise TypeError(f"vmas_environment: {type(base).__name__} is not a TorchRL VmasEnv; WorldState reads the "
                        f"VMAS world, so it needs one.")
    return vmas_env


def static_entities(world) -> list:
    """The entities agents can hit that do not move: non-agent entities that collide and are not movable."""
    return [e for e in world.landmarks if e.collide and not e.movable]


def _segment_count(shape) -> int:
    return 4 if isinstance(shape, Box) else 1


@dataclass(frozen=True)
class WorldGeometry:
    """What does not change in a VMAS world.

    ``radii``: each agent's radius (a non-sphere agent: its circumscribed radius).
    ``segment_entity``/``segment_thickness``: per static segment, its entity's index in
    ``entity_names`` and the distance from the segment to the entity's boundary (a sphere's
    radius, else 0). ``arena``: the half widths (x, y) VMAS clamps positions to, or None.
    ``dt``, ``substeps`` and per agent ``mass``, ``drag`` (the agent's, else the world's),
    ``u_multiplier``, ``u_range``, ``max_speed``, ``v_range``: what :func:`one_step_reach` reads;
    ``f_range`` (the force clamp, or None) and ``velocity_control`` (a VMAS controller turns the
    action, a desired velocity, into a force) also :func:`braking_share`.
    ``action_norm``: where the scenario clamps each agent's action to a disc (VMAS's give_way clamps
    the square of desired velocities to a circle), its radius in units of the action range, else
    None (the action set is the box); found by :func:`action_norm_limit`, not read from the world.
    """

    radii: tuple[float, ...]
    entity_names: tuple[str, ...]
    segment_entity: tuple[int, ...]
    segment_thickness: tuple[float, ...]
    arena: tuple[float, float] | None
    dt: float
    mass: tuple[float, ...]
    drag: tuple[float, ...]
    u_multiplier: tuple[float, ...]
    u_range: tuple[float, ...]
    max_speed: tuple[float | None, ...]
    v_range: tuple[float | None, ...]
    f_range: tuple[float | None, ...] = ()
    velocity_control: tuple[bool, ...] = ()
    action_norm: float | None = None

    @property
    def n_agents(self) -> int:
        return len(self.radii)

    @property
    def num_segments(self) -> int:
        return len(self.segment_entity)

    @property
    def uniform_radius(self) -> float | None:
        """The agents' common radius, or None when they differ."""
        return self.radii[0] if len(set(self.radii)) == 1 else None


def world_geometry(world) -> WorldGeometry:
    """:class:`WorldGeometry` of a VMAS ``World``."""
    agents = world.agents
    entities = static_entities(world)
    segment_entity, thickness = [], []
    for index, entity in enumerate(entities):
        n = _segment_count(entity.shape)
        segment_entity += [index] * n
        thickness += [float(entity.shape.radius) if isinstance(entity.shape, Sphere) else 0.0] * n
    arena = None
    if world.x_semidim is not None or world.y_semidim is not None:
        arena = (math.inf if world.x_semidim is None else float(world.x_semidim),
                 math.inf if world.y_semidim is None else float(world.y_semidim))
    scalar = lambda v: None if v is None else float(v)  # noqa: E731
    return WorldGeometry(
        radii=tuple(float(a.shape.circumscribed_radius()) for a in agents),
        entity_names=tuple(e.name for e in entities), segment_entity=tuple(segment_entity),
        segment_thickness=tuple(thickness), arena=arena, dt=float(world.dt),
        mass=tuple(float(a.mass) for a in agents),
        drag=tuple(float(a.drag if a.drag is not None else world._drag) for a in agents),
        u_multiplier=tuple(float(a.u_multiplier) for a in agents), u_range=tuple(float(a.u_range) for a in agents),
        max_speed=tuple(scalar(a.max_speed) for a in agents), v_range=tuple(scalar(a.v_range) for a in agents),
        f_range=tuple(scalar(a.f_range) for a in agents),
        velocity_control=tuple(getattr(a, "controller", None) is not None for a in agents),
    )


def action_norm_limit(env: EnvBase) -> float | None:
    """The radius of the disc a scenario clamps each agent's 2-D action to, or None for the box.

    Executes the box's corner (1, 1) once for every agent and reads the executed action
    (:class:`WorldState`): a clamp to a disc of radius R < sqrt(2) returns the corner scaled
    to norm R, along the same direction. Anything else (the corner itself, a delay queue's
    zeros, a random disturbance) is read as the box. Steps ``env`` (build a probe env for it)."""
    spec = env.full_action_spec[keys.ACTION]
    if spec.shape[-1] != 2:
        return None
    tensordict = env.reset()
    tensordict.set(keys.ACTION, torch.ones(spec.shape, dtype=spec.dtype, device=spec.device))
    executed = env.step(tensordict).get(("next", *keys.EXECUTED_ACTION), None)
    if executed is None:
        return None
    norm = torch.linalg.vector_norm(executed, dim=-1)
    along = executed.sum(-1) / (math.sqrt(2) * norm.clamp(min=1e-12))  # cosine to the corner's direction
    if bool((along > 1 - 1e-6).all() and (norm > 0.1).all() and (norm < math.sqrt(2) * (1 - 1e-4)).all()):
        return float(norm.min())
    return None


def _top_speeds(geometry: WorldGeometry, i: int) -> list[float]:
    """Agent i's speed caps: ``max_speed``, ``v_range`` and, with drag, the terminal speed of full
    control force, u_range * u_multiplier / mass * dt / drag (VMAS's integrator v <- (1 - drag) v + F / m dt)."""
    caps = [v for v in (geometry.max_speed[i], geometry.v_range[i]) if v is not None]
    if geometry.drag[i] > 0:
        force = geometry.u_range[i] * geometry.u_multiplier[i]
        caps.append(force / geometry.mass[i] * geometry.dt / geometry.drag[i])
    return caps


def braking_share(geometry: WorldGeometry) -> float:
    """The least share of its top speed an agent sheds in one step of full braking: drag plus
    F / m * dt / v_top, where F is the force clamp ``f_range`` for an agent a velocity controller
    drives (its action is a velocity) and the control force u_range * u_multiplier (at most
    ``f_range``) otherwise; 1 where nothing bounds it. A barrier that lets a row's gap close by
    more than this share per step can bring an agent to the margin faster than it can stop there
    (VMAS give_way: 1.1 / 1 * 0.05 / 0.5 = 0.11; passage and simple_spread: 0.25 + 0.25 = 0.5)."""
    share = 1.0
    for i in range(geometry.n_agents):
        caps = _top_speeds(geometry, i)
        f_range = geometry.f_range[i] if geometry.f_range else None
        control = None if geometry.velocity_control and geometry.velocity_control[i] \
            else geometry.u_range[i] * geometry.u_multiplier[i]
        forces = [f for f in (control, f_range) if f is not None]
        if caps and forces:
            share = min(share, geometry.drag[i] + min(forces) / geometry.mass[i] * geometry.dt / min(caps))
    return share


def top_speed(geometry: WorldGeometry, i: int) -> float | None:
    """The fastest agent i's own control can make it go: the least of its speed caps
    (:func:`_top_speeds`); None where nothing bounds it. Only a contact force (a collision's
    push) moves an agent faster."""
    caps = _top_speeds(geometry, i)
    return min(caps) if caps else None


def one_step_reach(geometry: WorldGeometry) -> float:
    """The farthest any agent can move in one step, from the world's constants: dt times its
    :func:`top_speed`. A task with neither a cap nor drag has no bound: refused."""
    reach = 0.0
    for i in range(geometry.n_agents):
        speed = top_speed(geometry, i)
        if speed is None:
            raise ValueError("one_step_reach: an agent has no speed cap and the world no drag, so one step's reach "
                             "is unbounded; set the margins explicitly (safety.margin, safety.obstacle_margin, "
                             "safety.arena_margin).")
        reach = max(reach, speed * geometry.dt)
    return reach


def agent_state(world) -> Tensor:
    """Position and velocity of every agent, [B, N, 4]."""
    return torch.stack([torch.cat([a.state.pos, a.state.vel], -1) for a in world.agents], 1)


def static_segments(world, entities) -> Tensor:
    """The boundary segments (x1, y1, x2, y2) of ``entities``, [B, M, 4] (see the module docstring)."""
    parts = []
    for entity in entities:
        pos, rot, shape = entity.state.pos, entity.state.rot, entity.shape
        if isinstance(shape, Sphere):
            parts.append(torch.cat([pos, pos], -1).unsqueeze(1))
            continue
        c, s = torch.cos(rot), torch.sin(rot)  # [B, 1]
        if isinstance(shape, Line):
            half = shape.length / 2
            delta = torch.cat([c * half, s * half], -1)
            parts.append(torch.cat([pos - delta, pos + delta], -1).unsqueeze(1))
        elif isinstance(shape, Box):
            hl, hw = shape.length / 2, shape.width / 2
            corners = [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)]
            points = [pos + torch.cat([c * x - s * y, s * x + c * y], -1) for x, y in corners]
            parts.append(torch.stack([torch.cat([points[k], points[(k + 1) % 4]], -1) for k in range(4)], 1))
        else:
            raise TypeError(f"static_segments: entity {entity.name!r} has a {type(shape).__name__} shape; "
                            f"WorldState reads Sphere, Line and Box.")
    return torch.cat(parts, 1)


def _in_action_range(agent) -> Tensor:
    """The agent's current control in units of its action range (the env applies u_range *
    u_multiplier * a for a in [-1, 1])."""
    u = agent.action.u / agent.action.u_multiplier_tensor
    return u if agent.u_range == 1 else u / agent.action.u_range_tensor


def _recording(process_action):
    """``process_action`` that leaves the executed action on the agent (``agent.executed_action``):
    the action after the scenario's processing, or, for an agent a VMAS controller drives (whose
    ``process_force``, called inside ``process_action``, turns the action into a force), the
    controller's input."""

    def recording_process_action(agent):
        controller = getattr(agent, "controller", None)
        if controller is not None and not getattr(controller, "_records_executed_action", False):
            process_force = controller.process_force

            def recording_process_force():
                agent.executed_action = _in_action_range(agent)
                agent._executed_by_controller = True
                process_force()

            controller.process_force, controller._records_executed_action = recording_process_force, True
        agent._executed_by_controller = False
        process_action(agent)
        if not agent._executed_by_controller:
            agent.executed_action = _in_action_range(agent)

    return recording_process_action


class WorldState(Transform):
    """Adds the VMAS world's state to every reset and step (the module docstring lists the keys).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.libs.vmas import VmasEnv
        >>> env = TransformedEnv(VmasEnv("give_way", num_envs=2, continuous_actions=True), WorldState())
        >>> td = env.rollout(3)
        >>> td["agents", "state"].shape, td["world", "segments"].shape
        (torch.Size([2, 3, 2, 4]), torch.Size([2, 3, 8, 4]))
    """

    def __init__(self):
        super().__init__()
        self._world = None
        self._entities = None
        self._segments = None  # static entities move only at a reset: read there, reused every step

    def _attach(self):
        """Find the world and wrap the scenario's ``process_action`` to record the executed action."""
        if self._world is not None:
            return
        vmas_env = vmas_environment(self.parent)
        world, scenario = vmas_env.world, vmas_env.scenario
        self._world, self._entities = world, static_entities(world)
        if not getattr(scenario, "_records_executed_action", False):
            scenario.process_action = _recording(scenario.process_action)
            scenario._records_executed_action = True

    def _write(self, out: TensorDictBase, executed: bool) -> TensorDictBase:
        world = self._world
        out.set(keys.AGENT_STATE, agent_state(world))
        if self._entities:
            if self._segments is None or not executed:
                self._segments = static_segments(world, self._entities)
            out.set(keys.SEGMENTS, self._segments)
        if executed:
            out.set(keys.EXECUTED_ACTION, torch.stack([a.executed_action for a in world.agents], 1))
        return out

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._attach()
        return self._write(next_tensordict, executed=True)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._attach()
        out = self._write(tensordict_reset, executed=False)
        action = self.parent.full_action_spec[keys.ACTION]
        return out.set(keys.EXECUTED_ACTION, torch.zeros(action.shape, dtype=action.dtype, device=action.device))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        parent = self.parent
        world = vmas_environment(parent).world
        batch, device = parent.batch_size, parent.device
        n = len(world.agents)
        observation_spec[keys.AGENT_STATE] = Unbounded(shape=(*batch, n, STATE_SIZE), device=device)
        m = sum(_segment_count(e.shape) for e in static_entities(world))
        if m:
            if keys.WORLD not in observation_spec.keys():
                observation_spec[keys.WORLD] = Composite(shape=batch, device=device)
            observation_spec[keys.SEGMENTS] = Unbounded(shape=(*batch, m, 4), device=device)
        action = parent.full_action_spec[keys.ACTION]
        observation_spec[keys.EXECUTED_ACTION] = Unbounded(shape=action.shape, device=device, dtype=action.dtype)
        return observation_spec
