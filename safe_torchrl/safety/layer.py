"""The centralized safety layer, as a TensorDict module and as a TorchRL transform.

``SafetyLayer`` reads the agents' observations and (joint) action, builds the
linearized constraints G a <= h from the constraint model and the signals,
projects the joint action (hard or soft) and writes the safe action under the
action key, with the raw action, the slack, the infeasible flag and the
intervention size ||safe - raw|| beside it. It knows nothing of the learner:
put it after any policy, ``TensorDictSequential(policy, noise, safety_layer)``.

``SafetyTransform`` is the same layer on the env side,
``env.append_transform(SafetyTransform(layer))``: the env executes the safe
action while the policy's action stays where it was. TorchRL's TransformedEnv
hands an inverse transform a shallow copy, so a collector would store the
policy's action; the transform therefore records the executed action under
``("next", *applied_action_key)``, with the telemetry, for the collector to store.
"""
from __future__ import annotations

import functools
import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import Transform

from safe_torchrl import keys
from safe_torchrl.constraints import ConstraintSignals
from safe_torchrl.safety.model import ConstraintModel, linearize
from safe_torchrl.safety.projection import ON_INFEASIBLE, Status, project
from safe_torchrl.safety.solvers import SOLVER_NAMES

APPLIED_ACTION = (keys.AGENTS, "applied_action")


class SafetyLayer(TensorDictModuleBase):
    """Project the agents' joint action onto the learned, linearized safe set.

    Args:
        model: fitted constraint model (frozen here): a per-pair
            :class:`~safe_torchrl.safety.model.ConstraintModel` (fitted for this team) or a
            :class:`~safe_torchrl.safety.pairwise.PairwiseConstraintModel` (any team size).
        constraint: the constraint signals c(x) and their bound C (any
            :class:`~safe_torchrl.constraints.ConstraintSignals`, e.g. ``CollisionAvoidance``).
        soft: solve the soft (slack + L1 penalty) problem; else the hard one.
        rho: the soft problem's penalty weight (> 0), against 1/2 ||safe - raw||^2
            (:func:`~safe_torchrl.safety.projection.project`).
        low, high: the per-dimension action box; ``None`` (default): [-1, 1] as a policy
            module, the env's action-spec bounds under :class:`SafetyTransform`.
        action_box: keep the box in the QP (default). ``False`` solves the QP without it, as the
            paper's authors' soft QP does, and clips the answer to the box afterwards (an env that
            enforces its action range, as VMAS does, would refuse it otherwise); the clip may
            break a row the unboxed answer met.
        solver: projection backend, see :func:`safe_torchrl.safety.project`.
        decay: the share of the gap to the bound the next step may close, in (0, 1]
            (:meth:`ConstraintModel.linearized_constraints`); 1 is the paper's constraint.
        differentiable: keep the autograd graph from the safe action back to the
            raw action (for a loss through the projection); otherwise the raw
            action is detached before projecting.
        on_infeasible: hard only: ``"raw"`` (the paper's fallback: an infeasible QP executes the
            clipped raw action) or ``"least_violation"`` (the action of least total row
            violation); either way the step is flagged infeasible.
        state_key: where each agent's position and velocity are, [*B, N, 4] (what the
            constraint signals, the neighbour rows and a pairwise model read):
            ``("agents", "state")``, which :class:`~safe_torchrl.envs.world.WorldState` writes
            from the VMAS world, or ``None`` (default) for the observation, when its first
            four values are position and velocity. A per-pair model always reads the
            observation (the paper's joint state).
        static_rows: more rows of the same QP, ``(StaticConstraint, StaticConstraintModel)``
            pairs (agents against obstacles or the arena, :mod:`safe_torchrl.obstacles`), read
            from ``state_key`` and the step's ``("world", "segments")``. With them,
            ``model`` and ``constraint`` may be None (no agent-agent rows).
        action_norm: the radius of the disc the env clamps each agent's 2-D action to (units of
            the box; a task's ``WorldGeometry.action_norm``), or None (default) when the env
            executes the whole box. The QP then keeps each agent's action in the regular octagon
            inscribed in that disc (the box narrowed to ``action_norm * cos(pi / 8)`` and four
            diagonal rows per agent, never slackened in effect: their multiplier is far below
            ``rho``), where the env's clamp leaves the action as the QP chose it; in the box's
            corners the clamp would shorten the move the rows asked for. With the box only.
        static_decay: ``decay`` for the static rows (None, default: ``decay``).
        static_error_margin: ``error_margin`` for the static rows (default 0: their shared model's
            error is ~1e-4, and a reserve on both walls of a narrow corridor makes the two rows
            contradict each other).

    Example (an unfitted model, for shapes; fit one with ``fit_constraint_model``):
        >>> from tensordict.nn import TensorDictSequential
        >>> from safe_torchrl.constraints import CollisionAvoidance
        >>> from safe_torchrl.envs import make_env
        >>> from safe_torchrl.algorithms.common import make_actor
        >>> model = ConstraintModel(state_dim=30, action_dim=6, num_constraints=6, drift=True)
        >>> layer = SafetyLayer(model, CollisionAvoidance(3, 0.33), soft=True, decay=0.5)
        >>> policy = TensorDictSequential(make_actor(3, 10, 2, [16]), layer)
        >>> out = policy(make_env(4, max_steps=5).reset())
        >>> out["agents", "action"].shape, out["safety", "slack"].shape
        (torch.Size([4, 3, 2]), torch.Size([4, 6]))
    """

    def __init__(self, model: ConstraintModel, constraint: ConstraintSignals, *, soft: bool = True,
                 rho: float = 500.0, low: float | None = None, high: float | None = None, solver: str = "batched",
                 decay: float = 1.0, disturbance: float = 0.0, error_margin: float = 0.0,
                 differentiable: bool = False, on_infeasible: str = "raw", state_key=None, static_rows=(),
                 static_error_margin: float = 0.0, static_decay: float | None = None, action_box: bool = True,
                 action_norm: float | None = None,
                 observation_key=keys.OBSERVATION, action_key=keys.ACTION,
                 raw_action_key=keys.RAW_ACTION, slack_key=keys.SLACK, infeasible_key=keys.INFEASIBLE,
                 intervention_key=keys.INTERVENTION):
        super().__init__()
        if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not (math.isfinite(rho) and rho > 0):
            raise ValueError(f"SafetyLayer: rho={rho!r}; the soft penalty weight must be a finite number > 0 "
                             f"(the authors' code uses 1000).")
        if on_infeasible not in ON_INFEASIBLE:
            raise ValueError(f"SafetyLayer: on_infeasible={on_infeasible!r}; choose one of {ON_INFEASIBLE}.")
        if solver not in SOLVER_NAMES:
            raise ValueError(f"SafetyLayer: unknown solver {solver!r}; choose one of {sorted(SOLVER_NAMES)}.")
        if not 0 < decay <= 1:
            raise ValueError(f"SafetyLayer: decay={decay}; it must be in (0, 1] (1 is the paper's constraint).")
        if not (math.isfinite(disturbance) and disturbance >= 0):
            raise ValueError(f"SafetyLayer: disturbance={disturbance}; the disturbance bound must be a finite "
                             f"value >= 0 (0 = no robust tightening).")
        if not (math.isfinite(error_margin) and error_margin >= 0):
            raise ValueError(f"SafetyLayer: error_margin={error_margin}; it must be a finite value >= 0 "
                             f"(0 = trust the model's prediction).")
        self.box_from_env = low is None and high is None  # SafetyTransform reads the env's bounds
        low = -1.0 if low is None else low
        high = 1.0 if high is None else high
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"SafetyLayer: the action box low={low}, high={high} must be finite and non-empty "
                             f"(low < high).")
        if (model is None) != (constraint is None) or (model is None and not static_rows):
            raise ValueError("SafetyLayer: give a model with its constraint set, static_rows, or both.")
        # A per-pair model numbers its networks by constraint; with pair rows, by ordered pair.
        wanted = None if constraint is None else (
            constraint.n_agents * (constraint.n_agents - 1) if hasattr(constraint, "rows") else constraint.num_constraints)
        if model is not None and model.kind == "per_pair" and model.num_constraints != wanted:
            raise ValueError(f"SafetyLayer: the model has {model.num_constraints} constraints, the constraint "
                             f"set {wanted}; fit the model for this number of agents (or fit "
                             f"kind='pairwise', which serves any number).")
        self.model = None if model is None else model.requires_grad_(False)
        self.constraint = constraint
        self.static_constraints = [c for c, _ in static_rows]
        self.static_models = torch.nn.ModuleList([m.requires_grad_(False) for _, m in static_rows])
        self.state_key = state_key
        self.soft, self.rho, self.low, self.high = soft, float(rho), float(low), float(high)
        self.solver, self.differentiable, self.decay = solver, differentiable, float(decay)
        self.on_infeasible, self.action_box = on_infeasible, bool(action_box)
        self.disturbance, self.error_margin = float(disturbance), float(error_margin)
        if not (math.isfinite(static_error_margin) and static_error_margin >= 0):
            raise ValueError(f"SafetyLayer: static_error_margin={static_error_margin}; it must be a finite value >= 0.")
        self.static_error_margin = float(static_error_margin)
        if static_decay is not None and not 0 < static_decay <= 1:
            raise ValueError(f"SafetyLayer: static_decay={static_decay}; it must be in (0, 1] (None: decay).")
        self.static_decay = self.decay if static_decay is None else float(static_decay)
        if action_norm is not None and not (math.isfinite(action_norm) and action_norm > 0):
            raise ValueError(f"SafetyLayer: action_norm={action_norm!r}; the disc's radius must be a finite value > 0 "
                             "(None: the env executes the whole box).")
        self.action_norm = None if action_norm is None else float(action_norm)
        self.observation_key, self.action_key = observation_key, action_key
        self.raw_action_key, self.slack_key = raw_action_key, slack_key
        self.infeasible_key, self.intervention_key = infeasible_key, intervention_key
        self.in_keys = [observation_key, action_key] + ([state_key] if state_key is not None else [])
        self.out_keys = [action_key, raw_action_key, slack_key, infeasible_key, intervention_key]
        self._status_counts = None  # projected instances per Status since the last pop_status_counts()

    _KEY_NAMES = ("observation", "action", "raw_action", "slack", "infeasible", "intervention")

    def set_keys(self, **kwargs) -> "SafetyLayer":
        """TorchRL's convention for a module's keys: ``set_keys(action=("agent", "action"), ...)``
        for any of ``observation``, ``action``, ``raw_action``, ``slack``, ``infeasible``,
        ``intervention`` (the constructor's ``*_key`` arguments set the same). Returns the layer."""
        unknown = sorted(set(kwargs) - set(self._KEY_NAMES))
        if unknown:
            raise ValueError(f"SafetyLayer.set_keys: unknown key name(s) {unknown}; use {list(self._KEY_NAMES)}")
        for name, key in kwargs.items():
            setattr(self, f"{name}_key", key)
        self.in_keys = [self.observation_key, self.action_key]
        self.out_keys = [self.action_key, self.raw_action_key, self.slack_key, self.infeasible_key,
                         self.intervention_key]
        return self

    def pop_status_counts(self) -> dict[str, int]:
        """How many instances the layer projected with each outcome (:class:`Status` names,
        lower case) since the last call, and reset. ``approximate``: the rows are met, optimality
        not certified; ``unsolved``: neither solved nor proved infeasible (the clipped action)."""
        counts = self._status_counts
        self._status_counts = None
        values = counts.tolist() if counts is not None else [0] * len(Status)
        return {status.name.lower(): int(v) for status, v in zip(Status, values)}

    def check_shapes(self, observation_shape, action_shape) -> None:
        """Refuse data the model was not fitted for, naming both numbers (per-agent
        observations [*B, N, d] and actions [*B, N, m] against the model's N*d and N*m)."""
        n_obs, d = observation_shape[-2:]
        n_act, m = action_shape[-2:]
        model = self.model
        if model is None:
            return
        n_constraint = getattr(self.constraint, "n_agents", n_obs)
        if model.kind == "pairwise":
            if n_obs != n_act or n_obs != n_constraint or m != model.agent_action_dim or d < 4:
                raise ValueError(
                    f"SafetyLayer: the data has {n_obs} agents with observations of size {d} and {n_act} with "
                    f"actions of size {m}, the constraint set {n_constraint} agents; the pairwise model needs "
                    f"one team size throughout, actions of size {model.agent_action_dim} and observations "
                    f"that hold position and velocity.")
            return
        if n_obs != n_act or n_obs != n_constraint or n_obs * d != model.state_dim or n_act * m != model.action_dim:
            raise ValueError(
                f"SafetyLayer: the data has {n_obs} agents with observations of size {d} and {n_act} with actions "
                f"of size {m} (joint state {n_obs * d}, joint action {n_act * m}); the constraint model was fitted "
                f"for a joint state of {model.state_dim} and a joint action of {model.action_dim}"
                + (f", the constraint set for {n_constraint} agents" if n_constraint != n_obs else "")
                + ". Fit a model on this env (collect_random_transitions + fit_constraint_model).")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        raw = tensordict.get(self.action_key)
        self.check_shapes(observation.shape, raw.shape)
        batch_shape, agent_shape = raw.shape[:-2], raw.shape[-2:]
        if batch_shape.numel() == 0:  # an empty batch: nothing to project, every output empty
            empty = raw.new_zeros(batch_shape)
            return self._write(tensordict, raw, raw, raw.new_zeros(*batch_shape, self.num_rows), empty.bool(), empty)
        action = raw.reshape(-1, agent_shape.numel())
        if not self.differentiable:
            action = action.detach()
        with torch.no_grad():  # the model's dtype for the model, the action's for the projection
            model_dtype = next(self.parameters()).dtype
            flat = lambda x: None if x is None else x.reshape(-1, *x.shape[-2:]).to(model_dtype)  # noqa: E731
            state = None if self.state_key is None else tensordict.get(self.state_key)
            segments = tensordict.get(keys.SEGMENTS, None) if self.static_constraints else None
            G, h = self.linearized_constraints(flat(observation), flat(state), flat(segments))
        box = (self.low, self.high) if self.action_box else (None, None)
        octagon = self.action_box and self.action_norm is not None
        if octagon:
            box = (max(self.low, -self.action_norm * OCTAGON), min(self.high, self.action_norm * OCTAGON))
            G, h = octagon_rows(G, h, agent_shape[0], self.action_norm)
        result = project(action, G.to(action.dtype), h.to(action.dtype), soft=self.soft, rho=self.rho,
                         low=box[0], high=box[1], solver=self.solver, on_infeasible=self.on_infeasible)
        if octagon:  # the octagon's rows are the action set, not constraints: no slack of theirs is reported
            result = result._replace(slack=result.slack[..., : self.num_rows])
        if not self.action_box:
            result = result._replace(action=result.action.clamp(self.low, self.high))
        if result.status is not None:  # counted on the device: no host sync per step (bincount would sync)
            status = result.status.long().flatten()
            counts = torch.zeros(len(Status), dtype=torch.long, device=status.device).scatter_add_(
                0, status, torch.ones_like(status))
            self._status_counts = counts if self._status_counts is None else self._status_counts + counts
        intervention = torch.linalg.vector_norm((result.action - action).detach(), dim=-1)
        return self._write(tensordict, result.action.reshape(raw.shape), raw, result.slack.reshape(*batch_shape, -1),
                           result.infeasible.reshape(batch_shape), intervention.reshape(batch_shape))

    def _write(self, tensordict, safe, raw, slack, infeasible, intervention) -> TensorDictBase:
        tensordict.set(self.action_key, safe)
        tensordict.set(self.raw_action_key, raw)
        tensordict.set(self.slack_key, slack)
        tensordict.set(self.infeasible_key, infeasible)
        tensordict.set(self.intervention_key, intervention)
        return tensordict

    @property
    def num_rows(self) -> int:
        """K: the QP's rows per env (agent-agent, then each static kind's)."""
        own = 0 if self.constraint is None else self.constraint.num_constraints
        return own + sum(c.num_constraints for c in self.static_constraints)

    def linearized_constraints(self, observation, state=None, segments=None):
        """(G [B, K, A], h [B, K]) of per-agent observations [B, N, d] (and the world's state [B, N, 4]
        and segments, see ``state_key``): the constraint set's rows (with neighbour rows, the inactive
        ones as ``0 <= 1``), linearized by the model, then the static rows."""
        state = observation if state is None else state
        blocks = []
        constraint = self.constraint
        if constraint is not None:
            rows = constraint.rows(state) if hasattr(constraint, "rows") else None
            signal = constraint.signal(state) if rows is None else constraint.signal(state, rows)
            model_input = observation if self.model.kind == "per_pair" else state
            g, drift = self.model.sensitivities(model_input, rows)
            G, h = linearize(g, drift, signal.reshape(observation.shape[0], -1), constraint.bound, self.decay,
                             self.disturbance, self.error_margin)
            if rows is not None and not rows.dense:
                G = G * rows.active.unsqueeze(-1)
                h = torch.where(rows.active, h, torch.ones_like(h))
            blocks.append((G, h))
        for static, model in zip(self.static_constraints, self.static_models):
            blocks.append(model.linearized_constraints(static, state, segments, self.static_decay, self.disturbance,
                                                       self.static_error_margin))
        if len(blocks) == 1:
            return blocks[0]
        return torch.cat([G for G, _ in blocks], 1), torch.cat([h for _, h in blocks], 1)


OCTAGON = math.cos(math.pi / 8)  # the inscribed regular octagon's inradius, per unit of the disc's radius


def octagon_rows(G: Tensor, h: Tensor, n_agents: int, radius: float) -> tuple[Tensor, Tensor]:
    """(G, h) with four rows per agent appended, n . a_i <= radius cos(pi/8) for n = (+-1, +-1)/sqrt(2):
    with the box narrowed to radius cos(pi/8), the regular octagon inscribed in the disc |a_i| <= radius."""
    if G.shape[-1] != 2 * n_agents:
        raise ValueError(f"SafetyLayer: action_norm needs 2-D actions per agent; the joint action has {G.shape[-1]} "
                         f"values for {n_agents} agents (set action_norm=None).")
    rows = _octagon_normals(n_agents, G.device, G.dtype)
    batch = G.shape[0]
    bound = h.new_full((batch, rows.shape[0]), radius * OCTAGON)
    return torch.cat([G, rows.expand(batch, -1, -1)], 1), torch.cat([h, bound], 1)


@functools.lru_cache(maxsize=None)
def _octagon_normals(n_agents: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """[4N, 2N]: each agent's four diagonal unit normals on its own action (cached: the same every
    step; do not modify)."""
    normals = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], dtype=dtype) / math.sqrt(2.0)
    return torch.block_diag(*[normals] * n_agents).to(device)


class SafetyTransform(Transform):
    """:class:`SafetyLayer` as an env transform: the env executes the safe action.

    Writes into each step's ``next``: the executed action (``applied_action_key``),
    the slack, the infeasible flag and the intervention size.

    Example (``layer`` as in :class:`SafetyLayer`'s example):
        >>> from safe_torchrl.constraints import CollisionAvoidance
        >>> from safe_torchrl.envs import make_env
        >>> layer = SafetyLayer(ConstraintModel(30, 6, 6), CollisionAvoidance(3, 0.33))
        >>> env = make_env(4, max_steps=5).append_transform(SafetyTransform(layer))
        >>> data = env.rollout(5)
        >>> data["next", "agents", "applied_action"].shape  # what the env executed at each step
        torch.Size([4, 5, 3, 2])
    """

    def __init__(self, layer: SafetyLayer, applied_action_key=APPLIED_ACTION):
        super().__init__(in_keys_inv=[layer.observation_key, layer.action_key], out_keys_inv=[layer.action_key])
        self.layer = layer
        self.applied_action_key = applied_action_key
        self._recorded = [applied_action_key, layer.slack_key, layer.infeasible_key, layer.intervention_key]
        self._reset_values = None  # zeros of what is recorded, built on the first reset

    def set_container(self, container) -> None:
        """On ``append_transform``: refuse a model fitted for another env (agent count,
        observation or action size) now, not inside the first rollout."""
        super().set_container(container)
        parent, layer = self.parent, self.layer
        if parent is not None and layer.observation_key in parent.observation_spec.keys(True):
            action_spec = parent.full_action_spec[layer.action_key]
            layer.check_shapes(parent.observation_spec[layer.observation_key].shape, action_spec.shape)
            if layer.box_from_env and hasattr(action_spec.space, "low"):  # the env's bounds, if one box
                low, high = action_spec.space.low, action_spec.space.high
                if not (torch.all(low == low.flatten()[0]) and torch.all(high == high.flatten()[0])):
                    raise ValueError(f"SafetyTransform: the env's action bounds differ per dimension "
                                     f"(low {low.flatten().tolist()}, high {high.flatten().tolist()}); give "
                                     f"SafetyLayer(low=..., high=...) explicitly")
                layer.low, layer.high = float(low.flatten()[0]), float(high.flatten()[0])

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.layer(tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        layer = self.layer
        next_tensordict.set(self.applied_action_key, tensordict.get(layer.action_key))
        for key in self._recorded[1:]:
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._reset_values is None:
            self._reset_values = self._recorded_spec().zero()
        return tensordict_reset.update(self._reset_values.clone())

    def _recorded_spec(self) -> Composite:
        """Specs of what the transform writes into each step's ``next``."""
        parent = self.parent
        batch = parent.batch_size
        action_spec = parent.full_action_spec[self.layer.action_key]
        device = action_spec.device
        k = self.layer.num_rows
        spec = Composite(shape=batch, device=device)
        spec[self.applied_action_key] = action_spec.clone()
        spec[self.layer.slack_key] = Unbounded(shape=(*batch, k), device=device)
        spec[self.layer.infeasible_key] = Binary(n=None, shape=batch, device=device, dtype=torch.bool)
        spec[self.layer.intervention_key] = Unbounded(shape=batch, device=device)
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._reset_values = None  # the specs (batch, device) may have changed

        recorded = self._recorded_spec()
        for key in self._recorded:
            observation_spec[key] = recorded[key]
        return observation_spec


class StoreAppliedAction(Transform):
    """Replay-buffer transform: store the action the env executed (``SafetyTransform``'s
    ``("next", *applied_action_key)``) as the action, so a learner trains on what happened.

    Example:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), transform=StoreAppliedAction())
    """

    def __init__(self, applied_action_key=APPLIED_ACTION, action_key=keys.ACTION):
        super().__init__(in_keys_inv=[("next", *applied_action_key)], out_keys_inv=[action_key])
        self.applied_action_key, self.action_key = ("next", *applied_action_key), action_key

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.action_key, tensordict.get(self.applied_action_key))
