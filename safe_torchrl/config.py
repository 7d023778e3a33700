"""Dataclass schemas of every config group, registered in Hydra's ConfigStore.

The primary config extends ``ConfigSchema``, so Hydra rejects a misspelled key or
a value of the wrong type at start-up; :func:`validate` then checks ranges and
cross-field rules before any compute, with messages that name the bad value
and how to fix it.
"""
from __future__ import annotations

import importlib.util
import math
import os
import re
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf


class Init(str, Enum):
    safe = "safe"
    unsafe = "unsafe"


class Observation(str, Enum):
    paper = "paper"
    nearest = "nearest"


class TaskName(str, Enum):
    navigation = "navigation"
    vmas = "vmas"


class ConstraintKind(str, Enum):
    agent_agent = "agent_agent"
    agent_obstacle = "agent_obstacle"
    arena = "arena"


class Strategy(str, Enum):
    none = "none"
    hard = "hard"
    soft = "soft"
    lagrangian = "lagrangian"


class Solver(str, Enum):
    batched = "batched"
    cvxpylayers = "cvxpylayers"


class OnInfeasible(str, Enum):
    raw = "raw"
    least_violation = "least_violation"


class NoisePlacement(str, Enum):
    before_layer = "before_layer"
    after_layer = "after_layer"


class ModelKind(str, Enum):
    per_pair = "per_pair"
    pairwise = "pairwise"


class Collection(str, Enum):
    frames = "frames"
    episodes = "episodes"


class LoggerName(str, Enum):
    csv = "csv"
    tensorboard = "tensorboard"
    wandb = "wandb"


@dataclass
class EnvConfig:
    """The task: VMAS navigation with the paper's settings (safe_torchrl.envs.navigation), or any
    VMAS scenario (task=vmas, safe_torchrl.envs.tasks). The keys from ``init`` to
    ``spawn_half_width`` are navigation's; a VMAS scenario takes its own in ``scenario_kwargs``."""

    # navigation: SafeNavigation, the paper's task; vmas: the VMAS scenario env.scenario
    task: TaskName = TaskName.navigation
    # task=vmas: a VMAS scenario name (give_way, passage, simple_spread, ...) or 'package.module:Class'
    scenario: Optional[str] = None
    scenario_kwargs: Dict[str, Any] = field(default_factory=dict)  # task=vmas: the scenario's keyword arguments
    # agents in the team; task=vmas: passed as the scenario's n_agents keyword, null for the scenario's own
    n_agents: Optional[int] = 3
    # safe: agents start env.safe_separation apart; unsafe: anywhere, overlaps included (the paper's UI case)
    init: Init = Init.safe
    # bound of the uniform action disturbance, a share of the control authority (the paper's ED case: 1.0)
    disturbance: float = 0.0
    max_steps: int = 300  # steps per episode (a time-out after them)
    num_envs: int = 100  # parallel episodes per collection (the paper's block of 100)
    agent_radius: float = 0.15  # agent radius; two agents collide below twice this distance
    u_multiplier: float = 5.0  # control authority: the env applies u_multiplier * action as force
    max_speed: float = 0.2  # speed cap of every agent
    collision_penalty: float = 0.2  # reward penalty per colliding pair and step
    goal_tolerance: float = 0.02  # distance to the goal at which an agent has arrived (all arrived: terminated)
    # with init=safe (and in the constraint model's data), the least distance between agents at reset
    safe_separation: float = 0.51
    # the least distance between goals at reset; 0: uniform, goals may overlap (the authors' code: 0.51,
    # set by the paper_* experiments)
    goal_separation: float = 0.0
    # Half width of the square agents and goals are placed in; null: 1.0 * sqrt(n_agents / 3), the
    # paper's density at any team size (3 agents: the paper's [-1, 1]).
    spawn_half_width: Optional[float] = None
    # paper: position, velocity, goal and the others' positions (4 + 2 + 2(N-1) values, one team size);
    # nearest: velocity, goal and the env.observe_k nearest agents' relative position and velocity with a
    # mask (4 + 5k values for any team size: a policy that deploys at another one)
    observation: Observation = Observation.paper
    observe_k: int = 4  # observation=nearest: neighbours each agent sees (padded and masked when fewer exist)


@dataclass
class ConstraintModelConfig:
    """Data set D (random policy, safe init, no disturbance) and the fit of Eq. (2)."""

    # per_pair: one network per ordered pair on the joint state (the paper's); pairwise: one shared
    # network on what a pair sees (safe_torchrl/safety/pairwise.py), for any team size.
    kind: ModelKind = ModelKind.per_pair
    fit_agents: Optional[int] = None  # team size of the fit's data (null: env.n_agents); pairwise only
    pairwise_hidden: int = 64  # width of the pairwise network's two hidden layers
    episodes: int = 5000  # random-policy episodes of the fit's data set
    steps_per_episode: int = 199  # transitions kept per data-set episode
    num_envs: int = 500  # parallel envs collecting the data set
    hidden: int = 10  # hidden width of each per-pair network
    drift: bool = True  # the action-independent term drift(x); the paper's model has none (safety=paper_*)
    lr: float = 5e-4  # Adam learning rate of the fit
    batch_size: int = 256  # minibatch size of the fit
    epochs: int = 100  # most epochs of the fit
    # Early stopping: stop once the validation loss has not improved for this many epochs and keep
    # the best epoch's weights (null: every epoch, the last weights: the paper's fit).
    patience: Optional[int] = None
    val_fraction: float = 0.1  # share of the data held out to validate the fit
    seed: int = 0  # seed of the data collection and fit (independent of the run's seed: one model serves every seed)
    # where fitted models are cached and shared between runs (SAFE_TORCHRL_CACHE)
    cache_dir: str = "${oc.env:SAFE_TORCHRL_CACHE,'~/.cache/safe_torchrl'}"
    # how long a run waits for another process fitting the same model before it gives up with the holder's pid
    lock_timeout_s: float = 3600.0


@dataclass
class NeighboursConfig:
    """Rows for neighbour pairs only (null, null: every pair, the paper's); collisions still count
    over all pairs."""

    k: Optional[int] = None  # each agent's k nearest others (K_max = n_agents * k rows)
    radius: Optional[float] = None  # pairs closer than this (must exceed safety.margin)
    unordered: bool = False  # each pair once; the paper has (i, j) and (j, i)


@dataclass
class SafetyConfig:
    """The safety layer: ``strategy`` none (unconstrained), hard or soft."""

    # none (unconstrained), hard (Eq. 3), soft (Eq. 4, slack + L1 penalty), or lagrangian (no layer: a
    # cost and a multiplier in the on-policy learner's objective)
    strategy: Strategy = Strategy.soft
    # The kinds of rows: agent_agent (between agents' centres), agent_obstacle (agents off the static
    # entities), arena (agents inside the world's bounds); collisions are counted for every kind the task has.
    constraints: List[ConstraintKind] = field(default_factory=lambda: [ConstraintKind.agent_agent])
    # agent_agent: the distance the layer keeps between agent centres (the constraint bound C); null: the
    # contact distance plus two agents' one-step reach (safe_torchrl.envs.world.one_step_reach)
    margin: Optional[float] = 0.33
    # agent_obstacle: the distance kept from an agent's centre to an obstacle's boundary; null: the agent
    # radius plus one step's reach
    obstacle_margin: Optional[float] = None
    arena_margin: Optional[float] = None  # arena: the distance kept from the centre to the bounds; null: as above
    # agent_obstacle: rows per agent, for its nearest obstacle segments; 4, not 2: where boxes or walls meet,
    # up to 4 segments are within reach, and with 2 rows the one ahead gets its row too late to stop for it
    obstacle_k: int = 4
    # against 1/2 ||safe - raw||^2: the authors' code's 1000 is safety=paper_soft's; a task preset may set
    # its own (conf/env/give_way.yaml: 5000), which safety=soft keeps
    rho: float = 500.0
    # keep the action box [-1, 1] in the QP; false (safety=paper_soft: the authors' soft QP has none): the QP
    # is solved without it and its answer clipped to the env's action range, which VMAS enforces
    action_box: bool = True
    # projection backend: batched (exact, certified, pure torch) or cvxpylayers (the reference)
    solver: Solver = Solver.batched
    infeasible: OnInfeasible = OnInfeasible.raw  # hard: what an infeasible QP executes
    # The rows (defaults: soft's, conf/safety/soft.yaml; the paper's: conf/safety/paper_*.yaml).
    decay: float = 0.5  # share of the gap to the margin one step may close; 1 = the paper's constraint
    robust: bool = True  # tighten every row by the worst case of env.disturbance (robust rows)
    error_margin: float = 0.02  # distance kept in reserve for the constraint model's prediction error
    # the same reserve for the obstacle and arena rows (their shared model's error is ~1e-4); a reserve on
    # both walls of a corridor narrower than 2 (margin + reserve / decay) makes their rows contradict
    static_error_margin: float = 0.0
    # the obstacle and arena rows' decay; null: the smaller of safety.decay and the share of its top speed an
    # agent sheds in one step of full braking (safe_torchrl.envs.world.braking_share; give_way 0.11), so
    # that no agent reaches a wall's margin faster than it can stop there
    static_decay: Optional[float] = None
    differentiable: bool = False  # also project inside the actor loss
    # safety=lagrangian: the expected constraint cost per episode and agent the multiplier holds
    # the policy to (a step costs 1 when the agent ends inside a margin of safety.constraints)
    cost_budget: float = 0.0
    lambda_init: float = 0.0  # safety=lagrangian: the multiplier's start value
    lambda_lr: float = 0.05  # safety=lagrangian: the dual-ascent step on (episode cost - budget)
    neighbours: NeighboursConfig = field(default_factory=NeighboursConfig)
    model: ConstraintModelConfig = field(default_factory=ConstraintModelConfig)


@dataclass
class AlgoConfig:
    """What every algorithm's config has: its name. Each algorithm's own keys are in its config
    class, a subclass of this one (registered with it, :mod:`safe_torchrl.algorithms`)."""

    name: str = "maddpg"  # the learner (safe_torchrl/algorithms: maddpg, iddpg, mappo, ippo, masac)


@dataclass
class ConfigSchema:
    """The whole run. ``episodes`` training episodes are collected ``env.num_envs``
    at a time, each block followed by ``algo.updates_per_iteration`` updates."""

    env: EnvConfig = field(default_factory=EnvConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    experiment: str = "default"  # the preset's name (conf/experiment/*.yaml), part of the run directory's name
    episodes: int = 8000  # training episodes (rounded up to whole iterations of env.num_envs)
    # What an iteration collects. frames: env.num_envs x env.max_steps steps, an env that ends an
    # episode early starting its next one inside the block and carrying it into the next block.
    # episodes: every env is reset at the block's start and only its first episode counts (the steps
    # after it are neither stored nor counted), so an iteration is exactly env.num_envs episodes, as
    # the paper's authors' loop of 100-episode blocks collected them.
    collection: Collection = Collection.frames
    test_episodes: int = 100  # episodes of the final test (no noise, layer on), each env one episode
    # A short deterministic test during training, every test_every iterations (None: 4 points
    # over the run; 0: none), with test_episodes_periodic episodes.
    test_every: Optional[int] = None
    checkpoint_every: int = 1  # iterations between checkpoints (checkpoint.pt in the run dir); 0: none
    resume: Optional[str] = None  # a run directory to continue from its checkpoint (train.py resume=<dir>)
    test_episodes_periodic: int = 20  # episodes of each periodic test
    seed: int = 0  # seeds every stream (torch, numpy, random, VMAS); the test phase uses (seed + 10000) mod 2**32
    device: str = "cpu"  # where the env, networks and layer run: cpu or cuda[:i]
    threads: int = 1  # torch threads (0 = torch's default); 1 measured fastest here, see docs/BENCHMARKS.md
    logger: LoggerName = LoggerName.csv  # where per-iteration scalars go (run dir/log), besides metrics.json
    progress: bool = True  # a progress bar (false: one log line per iteration on the console instead)


def flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    """A nested config container as one level of dotted keys: {"safety.decay": 0.5, ...}."""
    if not isinstance(node, dict):
        return {prefix: node}
    out: dict[str, Any] = {}
    for key, value in node.items():
        out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def register_configs() -> None:
    """The schema in Hydra's ConfigStore, and the ``if_set`` resolver conf/config.yaml's run
    directory uses (``${if_set:x,a,b}`` is a when x is set, else b: a resumed run continues in
    its own directory)."""
    if not OmegaConf.has_resolver("if_set"):
        OmegaConf.register_new_resolver("if_set", lambda value, when_set, otherwise: when_set if value else otherwise)
    from safe_torchrl.algorithms import ALGORITHMS, config_class

    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=ConfigSchema)
    for name in ALGORITHMS:  # conf/algo/<name>.yaml starts from <name>_schema
        cs.store(group="algo", name=f"{name}_schema", node=config_class(name))


# Random sequential placement of disks (what VMAS does for a safe start, retrying each agent
# until it is far enough from the ones placed) jams near a covered share of ~0.55 of the
# square and slows down long before: refuse settings above this share.
MAX_PLACEMENT_COVERAGE = 0.3


def placement_coverage(n_agents: int, separation: float, half_width: float) -> float:
    """The share of the spawn square (grown by half the separation on each side) that ``n_agents``
    disks of diameter ``separation`` cover: what decides whether a safe start can be placed."""
    return n_agents * math.pi * (separation / 2) ** 2 / (2 * half_width + separation) ** 2


def _spawn_half_width(env) -> float:
    """The spawn square's half width: ``env.spawn_half_width``, or the paper's density for the team
    (navigation's ``arena_half_width``: 1.0 * sqrt(n_agents / 3))."""
    from safe_torchrl.envs.navigation import arena_half_width

    if env.spawn_half_width is not None:
        return env.spawn_half_width
    return arena_half_width(3 if env.n_agents is None else env.n_agents)


def _check_placement(env, safety) -> None:
    """A safe start (and the constraint model's data, which always starts safe) and separated goals
    must be placeable: otherwise VMAS's placement searches forever."""
    width = _spawn_half_width(env)
    ratio = (4 * MAX_PLACEMENT_COVERAGE / (env.n_agents * math.pi)) ** 0.5  # the largest s / (2 w + s)
    fits = ratio * 2 * width / (1 - ratio) if ratio < 1 else math.inf
    checks = [("env.safe_separation", env.safe_separation, "agents")] if (
        as_str(env.init) == "safe" or as_str(safety.strategy) != "none") else []
    checks.append(("env.goal_separation", getattr(env, "goal_separation", 0.0), "goals"))
    for key, separation, what in checks:
        coverage = placement_coverage(env.n_agents, separation, width)
        _check(coverage <= MAX_PLACEMENT_COVERAGE, key, separation,
               f"{env.n_agents} {what} at least {separation} apart cover {coverage:.0%} of the spawn square of "
               f"half width {width:.3g} (env.spawn_half_width), more than the {MAX_PLACEMENT_COVERAGE:.0%} random "
               f"placement can fill without searching forever; use {key} <= {fits:.3g}, a larger "
               "env.spawn_half_width, or fewer agents")


def physical_memory_bytes() -> int:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def per_pair_fit_bytes(n_agents: int, model) -> int:
    """About how much memory fitting the per-pair model takes: its K = N (N - 1) networks on the
    joint state (weights, gradients and Adam's two moments, float32) plus the data set (states,
    actions and K signals, twice) and one batch's hidden activations. The navigation observation
    is position, velocity, goal offset and the others' offsets: 6 + 2 (N - 1) values per agent."""
    k, state, action = n_agents * (n_agents - 1), n_agents * (6 + 2 * (n_agents - 1)), 2 * n_agents
    params = k * (state * model.hidden + model.hidden + (model.hidden + 1) * (action + 1))
    transitions = model.episodes * model.steps_per_episode
    data = transitions * (2 * state + action + 2 * k)
    activations = model.batch_size * k * (model.hidden + action + 1) * 3
    return 4 * (4 * params + data + activations)


def _mlp_parameters(inputs: int, hidden: list[int], outputs: int) -> int:
    widths = [inputs, *hidden, outputs]
    return sum((a + 1) * b for a, b in zip(widths, widths[1:]))


def run_memory_bytes(cfg, n_agents: int, obs_size: int, action_size: int) -> dict[str, int]:
    """About how much memory a run's learner takes, by the key that sizes each part (float32):
    the replay buffer (``algo.buffer_size`` transitions of every agent's observation, next
    observation, four action-sized entries and a few flags), one collected batch
    (``env.num_envs`` x ``env.max_steps`` such steps), the test phase's rollout (``test_episodes``
    envs in parallel, each step kept: the larger of it and the periodic tests'), and the networks
    (per agent: an actor, and two critics on the joint observation and action, the upper bound of
    every learner here) with their targets, gradients and Adam's two moments. An over-estimate on
    purpose: it refuses settings that cannot fit, not settings that barely do."""
    algo = cfg.algo
    step = 4 * n_agents * (2 * obs_size + 4 * action_size + 16)
    actor = _mlp_parameters(obs_size, list(algo.actor_hidden), 2 * action_size)
    critic = _mlp_parameters(n_agents * (obs_size + action_size), list(algo.critic_hidden), 1)
    widest = max([*algo.actor_hidden, *algo.critic_hidden])
    batch = int(algo.get("batch_size", None) or algo.get("minibatch_size", None) or 1)
    test_key = "test_episodes" if cfg.test_episodes >= cfg.test_episodes_periodic else "test_episodes_periodic"
    return {"algo.buffer_size": step * int(algo.get("buffer_size", None) or 0),
            "env.num_envs": step * int(cfg.env.num_envs) * int(cfg.env.max_steps),
            test_key: step * int(cfg[test_key]) * int(cfg.env.max_steps),
            "algo.actor_hidden": 4 * 5 * n_agents * actor + 4 * 3 * batch * n_agents * widest,
            "algo.critic_hidden": 4 * 5 * n_agents * 2 * critic}


def check_run_memory(cfg, n_agents: int, parts_of: tuple[str, ...] | None = None) -> None:
    """Refuse a run that would not fit in this machine's memory, naming the key that sizes the
    largest part; ``parts_of``: only those parts (an evaluation's rollout: ``("test_episodes",)``)."""
    from safe_torchrl.envs.tasks import probe_task

    _, obs_size, action_size = probe_task(cfg.env)
    parts, have = run_memory_bytes(cfg, n_agents, obs_size, action_size), physical_memory_bytes()
    parts = {k: v for k, v in parts.items() if parts_of is None or k in parts_of}
    if sum(parts.values()) > 0.8 * have:
        key = max(parts, key=parts.get)
        if key in ("env.num_envs", "test_episodes", "test_episodes_periodic") and \
                cfg.env.max_steps > OmegaConf.select(cfg, key):  # that part is this count x env.max_steps
            key = "env.max_steps"
        _check(False, key, OmegaConf.select(cfg, key), f"the run would need about {sum(parts.values()) / 2**30:.1f} GiB "
               f"({', '.join(f'{k}: {v / 2**30:.1f}' for k, v in parts.items())} GiB; "
               f"safe_torchrl.config.run_memory_bytes), this machine has {have / 2**30:.1f} GiB; lower {key}")


def check_value(ok: bool, key: str, value: Any, rule: str) -> None:
    """Refuse ``key=value`` unless ``ok``, saying the rule (and so the fix): every config check's form."""
    if not ok:
        raise ValueError(f"config: {key}={value!r} is invalid: {rule}")


_check = check_value


# Python packages the optional loggers need.
LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}


def _leaves(node: Any, prefix: str = ""):
    """(dotted key, value) of every leaf of a plain container."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _leaves(value, f"{prefix}{key}.")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _leaves(value, f"{prefix}{i}.")
    else:
        yield prefix.rstrip("."), node


def run_schema(algo_name: str) -> DictConfig:
    """The schema of a run of algorithm ``algo_name``: :class:`ConfigSchema` with that algorithm's
    config class in ``algo`` (what a stored run's config is merged into to read it back)."""
    from safe_torchrl.algorithms import config_class

    return OmegaConf.merge(OmegaConf.structured(ConfigSchema), {"algo": OmegaConf.structured(config_class(algo_name))})


def unknown_keys(cfg: DictConfig) -> list[str]:
    """Keys of ``cfg`` (outside ``hydra``) that the schema does not define, e.g. added with ``+``."""
    schema = run_schema(OmegaConf.select(cfg, "algo.name"))

    def walk(node, reference, prefix):
        for key in node:
            if prefix == "" and key == "hydra":
                continue
            if key not in reference:
                yield f"{prefix}{key}"
            elif (OmegaConf.is_dict(node[key]) and OmegaConf.is_dict(reference[key])
                  and OmegaConf.get_type(reference[key]) is not dict):  # a free-form dict (scenario_kwargs) has any keys
                yield from walk(node[key], reference[key], f"{prefix}{key}.")

    return list(walk(cfg, schema, ""))


def _check_device(device: str) -> None:
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(f"config: device={device!r} is invalid: it is not a torch device; use 'cpu' or "
                         "'cuda[:i]'") from None
    _check(parsed.type in ("cpu", "cuda"), "device", device, "use 'cpu' or 'cuda[:i]'")
    _check(parsed.type != "cpu" or parsed.index in (None, 0), "device", device,
           "torch has one CPU device; use device=cpu (threads= sets how many cores it uses)")
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        _check(count > 0, "device", device, "torch sees no CUDA device here; use device=cpu")
        _check(parsed.index is None or parsed.index < count, "device", device,
               f"torch sees {count} CUDA device(s); use an index below {count}")


def _check_navigation(env, safety) -> None:
    """The keys of SafeNavigation (env.task=navigation)."""
    _check(not env.scenario and not env.scenario_kwargs, "env.scenario", env.scenario,
           "env.scenario and env.scenario_kwargs name a VMAS scenario: set env.task=vmas (or pick env=vmas), "
           "or leave them unset for navigation")
    _check(env.n_agents is not None and env.n_agents >= 2, "env.n_agents", env.n_agents,
           "at least 2 agents are needed")
    _check(env.disturbance >= 0, "env.disturbance", env.disturbance, "use a disturbance bound >= 0")
    _check(env.agent_radius > 0, "env.agent_radius", env.agent_radius, "the radius must be > 0")
    _check(env.max_speed > 0, "env.max_speed", env.max_speed, "the speed cap must be > 0")
    _check(env.u_multiplier > 0, "env.u_multiplier", env.u_multiplier,
           "the control authority must be > 0 (the paper uses 5)")
    _check(env.goal_tolerance >= 0, "env.goal_tolerance", env.goal_tolerance, "use a tolerance >= 0 (0.02)")
    width = _spawn_half_width(env)
    _check(width <= 0 or env.goal_tolerance < 2 * math.sqrt(2) * width, "env.goal_tolerance", env.goal_tolerance,
           f"a tolerance as large as the spawn square's diagonal ({2 * math.sqrt(2) * width:.3g}, from "
           f"env.spawn_half_width={env.spawn_half_width}) counts every agent as arrived at its first step, so every "
           "episode ends there; use a tolerance well below the diagonal, or a larger env.spawn_half_width (null: "
           "the paper's density)")
    _check(env.collision_penalty >= 0, "env.collision_penalty", env.collision_penalty, "use a penalty >= 0")
    _check(env.safe_separation >= 0, "env.safe_separation", env.safe_separation, "use a separation >= 0")
    _check(env.goal_separation >= 0, "env.goal_separation", env.goal_separation,
           "use a separation >= 0 (0: uniform goals)")
    # float32 positions: at 1e3 they still resolve 6e-5, 0.3% of one full-speed step (0.02); at 1e6 a
    # step rounds away and the agents never move.
    _check(env.spawn_half_width is None or 0 < env.spawn_half_width <= 1e3, "env.spawn_half_width",
           env.spawn_half_width, "use a half width in (0, 1000] (float32 positions in a larger arena no longer "
           "resolve one step's motion: at 1e6 the agents never move), or null for the paper's density")
    _check(env.observe_k >= 1, "env.observe_k", env.observe_k, "each agent must see at least 1 neighbour")
    _check(env.observe_k == 4 or as_str(env.observation) == "nearest", "env.observe_k", env.observe_k,
           "it sets the neighbours of env.observation=nearest, and the paper's observation (the default) sees "
           "every agent: set env.observation=nearest too, or drop env.observe_k")
    _check_placement(env, safety)


RETURN_MAX = 1e15  # squared (TD errors, Adam's second moments) with room for batch sums below float32's 3.4e38


def _check_return_range(cfg, n_agents: int) -> None:
    """The largest collision return a critic can be asked to fit (the penalty for every other
    agent, on every step of the discounted horizon) stays where its square is finite in float32:
    env.collision_penalty=1e19 passed the per-setting bound and made every critic update non-finite."""
    env, gamma = cfg.env, float(OmegaConf.select(cfg, "algo.gamma", default=1.0))
    horizon = env.max_steps if gamma >= 1 else min(env.max_steps, 1 / (1 - gamma))
    worst = env.collision_penalty * max(n_agents - 1, 1) * horizon
    _check(worst <= RETURN_MAX, "env.collision_penalty", env.collision_penalty,
           f"with {n_agents} agents and a horizon of {horizon:.4g} steps a return reaches {worst:.3g}, whose square "
           f"(the critic's loss, Adam's moments) overflows float32; keep penalty x (agents - 1) x horizon <= "
           f"{RETURN_MAX:.0e} (the paper uses 0.2)")


NAVIGATION_KEYS = ("init", "disturbance", "agent_radius", "u_multiplier", "max_speed", "collision_penalty",
                   "goal_tolerance", "safe_separation", "goal_separation", "spawn_half_width", "observation",
                   "observe_k")


def _check_vmas_task(env) -> None:
    """env.task=vmas: a scenario, and none of navigation's own keys changed (they would be ignored)."""
    _check(bool(env.scenario), "env.scenario", env.scenario,
           "env.task=vmas needs a scenario: a VMAS name (give_way, passage, simple_spread, ...) or "
           "'package.module:ClassName' of your own Scenario")
    defaults = EnvConfig()
    for key in NAVIGATION_KEYS:
        value, default = as_str(env[key]) if isinstance(env[key], Enum) else env[key], getattr(defaults, key)
        default = as_str(default) if isinstance(default, Enum) else default
        _check(value == default, f"env.{key}", value,
               f"it is a setting of navigation (env.task=navigation); the scenario {env.scenario!r} takes its own "
               f"settings in env.scenario_kwargs (leave env.{key} at {default!r})")
    _check(env.n_agents is None or env.n_agents >= 1, "env.n_agents", env.n_agents,
           "use >= 1 agents, or null for the scenario's own team")


def _check_task_constraints(cfg) -> int:
    """The task builds (the scenario exists and takes its keyword arguments), has bodies for each
    kind in safety.constraints, and each margin is at least its kind's contact distance. Returns
    the team size."""
    from safe_torchrl.collisions import kinds_of
    from safe_torchrl.envs.tasks import MARGIN_KEYS, constraint_margins, contact_distance, probe_task

    env, safety = cfg.env, cfg.safety
    geometry, _, action_size = probe_task(env)
    strategy = as_str(safety.strategy)
    kinds = [as_str(k) for k in safety.constraints]
    if strategy == "none":
        return geometry.n_agents
    _check(len(kinds) >= 1 and len(set(kinds)) == len(kinds), "safety.constraints", kinds,
           "list each kind once, at least one (agent_agent, agent_obstacle, arena)")
    available = kinds_of(geometry)
    for kind in kinds:
        _check(kind in available, "safety.constraints", kinds,
               f"the task has no bodies for {kind!r} ({'no static collidable entities' if kind == 'agent_obstacle' else 'no world bounds (x_semidim, y_semidim)' if kind == 'arena' else 'fewer than 2 agents'}); "
               f"it has {list(available)}: drop {kind!r}")
    static = [k for k in kinds if k != "agent_agent"]
    _check(not static or action_size == 2, "safety.constraints", kinds,
           f"the obstacle and arena rows' model acts on 2-d actions in the position plane; this task's actions "
           f"have {action_size} values")
    for kind, margin in constraint_margins(cfg).items():
        contact = contact_distance(geometry, kind)
        _check(margin >= contact, MARGIN_KEYS[kind], margin,
               f"it is below the contact distance {contact:.4g} of {kind} (the agents' radii); set "
               f"{MARGIN_KEYS[kind]} >= {contact:.4g}, or null for contact plus one step's reach")
    return geometry.n_agents


def _check_safety(cfg: DictConfig, n_agents: int, navigation: bool) -> None:
    """The safety group's rules (the layer, its rows and its model; the Lagrangian's keys)."""
    env, safety = cfg.env, cfg.safety
    _check(safety.rho > 0, "safety.rho", safety.rho,
           "the soft penalty weight must be > 0 (against 1/2 ||a - a0||^2; the authors' code uses 1000)")
    if navigation:
        _check(safety.margin is not None and safety.margin >= 2 * env.agent_radius, "safety.margin", safety.margin,
               f"it is below the collision distance 2 * env.agent_radius = {2 * env.agent_radius}; "
               f"set safety.margin >= {2 * env.agent_radius}")
    from safe_torchrl.envs.tasks import constraint_margins

    least = min(constraint_margins(cfg).values())
    _check(0 <= safety.error_margin < least, "safety.error_margin", safety.error_margin,
           f"the reserve for model error must be >= 0 and below the smallest margin {least:.4g}")
    _check(safety.static_decay is None or 0 < safety.static_decay <= 1, "safety.static_decay", safety.static_decay,
           "use a share in (0, 1], or null for the task's braking share")
    _check(safety.static_error_margin >= 0, "safety.static_error_margin", safety.static_error_margin,
           "the reserve must be >= 0 (0: trust the static rows' model)")
    _check(safety.obstacle_k >= 1, "safety.obstacle_k", safety.obstacle_k, "use >= 1 rows per agent")
    _check(0 < safety.decay <= 1, "safety.decay", safety.decay,
           "the barrier decay must be in (0, 1] (1 is the paper's one-step constraint)")
    neighbours = safety.neighbours
    _check(neighbours.k is None or 1 <= neighbours.k <= n_agents - 1, "safety.neighbours.k", neighbours.k,
           f"with {n_agents} agents use 1..{n_agents - 1} nearest agents, or null for every pair")
    _check(neighbours.radius is None or safety.margin is None or neighbours.radius > safety.margin,
           "safety.neighbours.radius",
           neighbours.radius, f"it must exceed safety.margin={safety.margin} (a pair needs its row before it "
           "reaches the margin), or be null for no radius")
    model = safety.model
    kind = as_str(model.kind)
    _check(model.fit_agents is None or model.fit_agents >= 2, "safety.model.fit_agents", model.fit_agents,
           "the fit needs at least 2 agents (or null: env.n_agents)")
    _check(model.fit_agents in (None, n_agents) or kind == "pairwise", "safety.model.fit_agents",
           model.fit_agents, f"a per-pair model serves only the team it was fitted on ({n_agents} agents); "
           "set safety.model.kind=pairwise to fit on another team size, or fit_agents=null")
    for key in ("episodes", "steps_per_episode", "num_envs", "hidden", "pairwise_hidden", "batch_size", "epochs"):
        _check(model[key] >= 1, f"safety.model.{key}", model[key], "it must be >= 1")
    _check(0 < model.lr <= 0.1, "safety.model.lr", model.lr, "use a learning rate in (0, 0.1] (the paper uses 5e-4; "
           "Adam at 1 gave a validation loss of 8199 against 0.86, and above it diverges, after the fit's data are "
           "collected)")
    _check(str(model.cache_dir).strip() != "", "safety.model.cache_dir", model.cache_dir,
           "an empty cache directory would put the models in the working directory; set safety.model.cache_dir "
           "(or SAFE_TORCHRL_CACHE, if it is set but empty) to a directory, or unset it for ~/.cache/safe_torchrl")
    _check(model.lock_timeout_s > 0, "safety.model.lock_timeout_s", model.lock_timeout_s,
           "use a wait > 0 seconds for another run's fit of the same model")
    _check(0 <= model.seed <= 2**32 - 1, "safety.model.seed", model.seed, "use a seed in 0..2**32 - 1 (4294967295)")
    if kind == "per_pair":
        need, have = per_pair_fit_bytes(n_agents, model), physical_memory_bytes()
        _check(need <= 0.8 * have, "env.n_agents", n_agents,
               f"the per-pair constraint model's fit needs about {need / 2**30:.1f} GiB here (its "
               f"{n_agents * (n_agents - 1)} networks each read the joint state), this machine has "
               f"{have / 2**30:.1f} GiB; set safety.model.kind=pairwise (one network for every pair, any "
               "team size), or use fewer agents")
    _check(0 <= model.val_fraction < 1, "safety.model.val_fraction", model.val_fraction, "it must be in [0, 1)")
    from safe_torchrl.safety.data import validation_size

    transitions = model.episodes * model.steps_per_episode
    _check(validation_size(transitions, model.val_fraction) < transitions, "safety.model.val_fraction",
           model.val_fraction, f"it holds out all {transitions} transitions of the fit's data (safety.model.episodes x "
           "steps_per_episode), leaving none to train on; lower it or collect more episodes")
    _check(model.patience is None or model.patience >= 1, "safety.model.patience", model.patience,
           "use >= 1 epochs, or null for no early stopping")
    _check(model.patience is None or model.val_fraction > 0, "safety.model.patience", model.patience,
           "early stopping needs a validation share: set safety.model.val_fraction > 0, or patience=null")
    _check(safety.cost_budget >= 0, "safety.cost_budget", safety.cost_budget,
           "the expected cost per episode cannot be negative; use a budget >= 0 (0: no margin violations)")
    _check(safety.lambda_init >= 0, "safety.lambda_init", safety.lambda_init, "the multiplier starts at >= 0")
    _check(safety.lambda_lr >= 0, "safety.lambda_lr", safety.lambda_lr, "use a dual step >= 0 (0: a fixed lambda)")


def ignored_safety_keys(cfg: DictConfig) -> dict[str, Any]:
    """Under safety=none: the safety keys set away from the schema's defaults (none of them is
    used; the trainer says so once in the log)."""
    if as_str(cfg.safety.strategy) != "none":
        return {}
    default = flatten(OmegaConf.to_container(OmegaConf.structured(SafetyConfig), resolve=True, enum_to_str=True))
    now = flatten(OmegaConf.to_container(cfg.safety, resolve=True, enum_to_str=True))
    operational = {"strategy", "model.cache_dir", "model.lock_timeout_s"}
    return {f"safety.{k}": v for k, v in now.items() if k not in operational and default.get(k) != v}


FLOAT32_SAFE = 1.8e19  # ~ sqrt(3.4e38): a product of two settings stays finite in float32
FLOAT32_TINY = 1.2e-38  # float32's smallest normal number: anything smaller is 0 or denormal there
MAX_THREADS = 256  # threads=100000 made torch's thread pool segfault; a cluster node may have more cores


def validate(cfg: DictConfig | ConfigSchema, *, training: bool = True) -> None:
    """Range and cross-field checks; raises ValueError naming the key, the value and the fix.
    ``training=False`` (a deployment, which builds no learner at its team size and estimates its
    own rollout's memory): without the training run's memory estimate."""
    from safe_torchrl.algorithms import ALGORITHMS, check_config, config_class

    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg)
    name = OmegaConf.select(cfg, "algo.name")
    _check(name in ALGORITHMS, "algo.name", name,
           f"choose one of {sorted(ALGORITHMS)} (algo=<name> picks conf/algo/<name>.yaml)")
    node_type = OmegaConf.get_type(cfg.algo)
    if node_type in (None, dict, AlgoConfig):  # a plain or schema-default config: the named learner's defaults
        cfg = OmegaConf.merge(run_schema(name), OmegaConf.to_container(cfg))
        node_type = OmegaConf.get_type(cfg.algo)
    group_schema = getattr(node_type, "__name__", str(node_type))
    _check(issubclass(config_class(name), node_type), "algo.name", name,
           f"the algo group holds {group_schema}'s keys; pick the learner with algo={name} (its "
           f"conf/algo/{name}.yaml), not algo.name={name}")
    extra = unknown_keys(cfg)
    if extra:
        raise ValueError(f"config: {', '.join(extra)} is not a key of the schema (added with '+'?): check the "
                         "spelling against `python train.py --cfg job`, or drop it")
    plain = {key: OmegaConf.to_container(cfg[key], resolve=True, enum_to_str=True) if OmegaConf.is_config(cfg[key])
             else cfg[key] for key in cfg if key != "hydra"}
    for key, value in _leaves(plain):
        _check(not (isinstance(value, float) and not math.isfinite(value)), key, value,
               "every number must be finite")
        _check(isinstance(value, bool) or not isinstance(value, (int, float)) or abs(value) <= FLOAT32_SAFE, key,
               value, f"the run computes in float32, where the env and the layer multiply settings together: every "
               f"number must stay within +-{FLOAT32_SAFE:.3g} (the square root of float32's largest value), or "
               "products overflow to inf and NaN (e.g. env.u_multiplier=1e30 froze the agents)")
        _check(isinstance(value, bool) or not isinstance(value, float) or value == 0 or abs(value) >= FLOAT32_TINY,
               key, value, f"the run computes in float32, where a number below {FLOAT32_TINY:.3g} in size rounds to "
               "0 (env.u_multiplier=1e-46 passed '> 0' and failed in the fit); use 0 or a larger value")
    env, safety = cfg.env, cfg.safety
    _check(re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*", str(cfg.experiment)) is not None, "experiment",
           cfg.experiment, "it names the run directory: use letters, digits and _ . + - (no '/', no leading '.')")
    _check(0 <= cfg.seed <= 2**32 - 1, "seed", cfg.seed, "use a seed in 0..2**32 - 1 (4294967295), as numpy and "
           "VMAS require")
    _check(env.max_steps >= 1, "env.max_steps", env.max_steps, "episodes need at least 1 step")
    _check(env.num_envs >= 1, "env.num_envs", env.num_envs, "use at least 1 parallel env")
    navigation = as_str(env.task) == "navigation"
    if navigation:
        _check_navigation(env, safety)
    else:
        _check_vmas_task(env)
    n_agents = _check_task_constraints(cfg)
    if navigation:
        _check_return_range(cfg, n_agents)
    # Under safety=none every safety key is ignored (the trainer logs the ones set): the learner's
    # rules see the safety group's defaults.
    if as_str(safety.strategy) != "none":
        _check_safety(cfg, n_agents, navigation)
        check_config(cfg)  # the algorithm's own keys (its module's check_config)
    else:
        check_config(OmegaConf.merge(cfg, {"safety": OmegaConf.structured(SafetyConfig(strategy=Strategy.none))}))
    if training:
        check_run_memory(cfg, n_agents)
    _check(cfg.episodes >= 1, "episodes", cfg.episodes, "train for at least 1 episode")
    _check(cfg.test_episodes >= 0, "test_episodes", cfg.test_episodes, "it must be >= 0")
    _check(cfg.test_every is None or cfg.test_every >= 0, "test_every", cfg.test_every,
           "use a number of iterations >= 0 (0 = no periodic test), or null for 4 tests over the run")
    _check(cfg.checkpoint_every >= 0, "checkpoint_every", cfg.checkpoint_every,
           "use a number of iterations >= 0 (0 = no checkpoints)")
    _check(cfg.test_episodes_periodic >= 1, "test_episodes_periodic", cfg.test_episodes_periodic, "it must be >= 1")
    most = max(MAX_THREADS, os.cpu_count() or 1)
    _check(0 <= cfg.threads <= most, "threads", cfg.threads,
           f"use 0 (torch's default) or 1..{most} (more threads than that make torch's pool fail; this machine has "
           f"{os.cpu_count()} cores)")
    logger = as_str(cfg.logger)
    package = LOGGER_PACKAGES.get(logger)
    _check(package is None or importlib.util.find_spec(package) is not None, "logger", logger,
           f"the package {package!r} is not installed; pip install {package}, or use logger=csv")
    _check_device(str(cfg.device))


def as_str(value) -> str:
    """An enum-typed config value (e.g. ``cfg.safety.strategy``) as its plain string."""
    return value.value if isinstance(value, Enum) else str(value)
