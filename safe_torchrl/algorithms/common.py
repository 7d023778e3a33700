"""Helpers every learner may use: per-agent deterministic and tanh-Gaussian policies, per-agent
gradient clipping, the actor loss of a deterministic policy scored by a (detached) critic, and an
off-policy learner's replay of executed transitions."""
from __future__ import annotations

import logging

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import Tensor, nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import DDPGLoss

from safe_torchrl import keys
from safe_torchrl.config import as_str, check_value
from safe_torchrl.envs import per_agent_flags
from safe_torchrl.metrics import collected_steps

log = logging.getLogger(__name__)
STATE_ACTION_VALUE = (keys.AGENTS, "state_action_value")


def make_actor(n_agents: int, obs_dim: int, action_dim: int, hidden: list[int], device="cpu") -> TensorDictModule:
    """Decentralized deterministic actors pi_i(x_i): obs -> hidden (ReLU) -> tanh action, one net per agent."""
    mlp = MultiAgentMLP(
        n_agent_inputs=obs_dim, n_agent_outputs=action_dim, n_agents=n_agents, centralized=False,
        share_params=False, device=device, num_cells=list(hidden), activation_class=nn.ReLU,
    )
    return TensorDictModule(nn.Sequential(mlp, nn.Tanh()), in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])


def clip_grad_norm_per_agent(params, max_norm: float) -> Tensor:
    """Clip the gradient of each agent's network to ``max_norm`` on its own; returns the norms [N].

    ``MultiAgentMLP`` (``share_params=False``) stacks the agents' parameters along a leading
    agent dimension, so one ``clip_grad_norm_`` over them would let one agent's large gradient
    shrink every agent's step. Here agent i's norm is over slice i of every parameter, and
    only that slice is scaled (torch's rule: ``max_norm / (norm + 1e-6)``, at most 1)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(0)
    n = grads[0].shape[0]
    if any(g.ndim == 0 or g.shape[0] != n for g in grads):
        raise ValueError(f"clip_grad_norm_per_agent: every parameter needs a leading agent dimension of {n}, got "
                         f"shapes {[tuple(g.shape) for g in grads]}")
    norms = torch.stack([g.detach().reshape(n, -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.reshape(n, *([1] * (g.ndim - 1))).to(g.dtype))
    return norms


def own_action_only(own: Tensor, others: Tensor) -> Tensor:
    """One joint action per agent: row i holds agent i's ``own`` action and the
    ``others`` (detached) everywhere else. [*B, N, m] x2 -> [*B, N, N, m]."""
    n = own.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=own.device).unsqueeze(-1)  # [N(row), N, 1]
    return torch.where(eye, own.unsqueeze(-3), others.detach().unsqueeze(-3))


def project_each_critic(projection, td: TensorDictBase, joint: Tensor, observation_key, action_key) -> Tensor:
    """Each critic's joint action [*B, N, N, m] (:func:`own_action_only`) through ``projection`` (a
    differentiable safety layer), with the observations of ``td`` [*B, N, d]: the executed action
    agent i's update sees when its own action changes and the others' stay."""
    observation = td.get(observation_key)
    rows = joint.shape[:-2].numel()
    obs_rows = observation.unsqueeze(-3).expand(*joint.shape[:-2], *observation.shape[-2:])
    flat = TensorDict({observation_key: obs_rows.reshape(rows, *observation.shape[-2:]),
                       action_key: joint.reshape(rows, *joint.shape[-2:])}, batch_size=[rows])
    return projection(flat).get(action_key).reshape(joint.shape)


def actor_loss_from_critic(loss: DDPGLoss, td: TensorDictBase) -> tuple[Tensor, dict]:
    """-Q of ``td`` (observations and the actors' actions set) under ``loss``'s critic, detached
    (the critic is not trained by the actor loss), reduced as ``loss.reduction`` says."""
    with loss.value_network_params.detach().to_module(loss.value_network):
        td = loss.value_network(td)
    loss_actor = -td.get(loss.tensor_keys.state_action_value).squeeze(-1)
    if loss.reduction == "none":
        return loss_actor, {}
    return (loss_actor.sum() if loss.reduction == "sum" else loss_actor.mean()), {}


def make_policy(n_agents: int, obs_dim: int, action_dim: int, hidden: list[int], share_params: bool,
                device="cpu", activation=nn.Tanh) -> ProbabilisticActor:
    """Each agent's tanh-bounded Gaussian policy on its own observation: actions in [-1, 1],
    log-probabilities under ``("agents", "action_log_prob")``; its mode under
    ``ExplorationType.DETERMINISTIC`` (the test phase)."""
    net = nn.Sequential(
        MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=2 * action_dim, n_agents=n_agents, centralized=False,
                      share_params=share_params, device=device, num_cells=list(hidden), activation_class=activation),
        NormalParamExtractor())
    module = TensorDictModule(net, in_keys=[keys.OBSERVATION], out_keys=[(keys.AGENTS, "loc"), (keys.AGENTS, "scale")])
    return ProbabilisticActor(module, in_keys=[(keys.AGENTS, "loc"), (keys.AGENTS, "scale")], out_keys=[keys.ACTION],
                              distribution_class=TanhNormal, distribution_kwargs={"low": -1.0, "high": 1.0},
                              return_log_prob=True)


def executed_transitions(batch: TensorDictBase) -> TensorDictBase:
    """The batch as the replay buffer stores it: the action the env executed (after
    the safety layer and the disturbance), done flags per agent, flattened; with
    ``collection=episodes`` only the steps the block keeps (:func:`collected_steps`).

    TD(0) bootstraps unless ``terminated`` (every agent at its goal); a time-out is
    ``truncated`` only, so the last step of a timed-out episode still bootstraps."""
    batch = collected_steps(batch).clone(False)
    batch.set(keys.ACTION, batch.get(("next", *keys.EXECUTED_ACTION)))
    return per_agent_flags(batch).reshape(-1)


def make_replay_buffer(algo, device) -> TensorDictReplayBuffer:
    """An off-policy learner's buffer of executed transitions: ``algo.buffer_size`` of them, minibatches
    of ``algo.batch_size`` drawn uniformly with replacement."""
    return TensorDictReplayBuffer(storage=LazyTensorStorage(algo.buffer_size, device=device), sampler=RandomSampler(),
                                  batch_size=algo.batch_size)



class LossSums:
    """An update's per-step diagnostics, summed on the device and read once an iteration: no host
    sync per gradient step for them. float64 sums of the float32 values, in step order: the same
    additions, to the bit, as summing their ``.item()`` in Python."""

    def __init__(self, names, device):
        self.sums = {name: torch.zeros((), dtype=torch.float64, device=device) for name in names}

    def add(self, values: dict[str, Tensor], ok: Tensor | bool = True) -> None:
        """``ok`` (a device bool): a skipped step's values (maybe NaN) add nothing."""
        for name in self.sums:
            value = values[name].detach().double()
            self.sums[name] += value if ok is True else torch.where(ok, value, 0.0)

    def means(self, steps: int) -> dict[str, float]:
        return {name: float(total) / max(steps, 1) for name, total in self.sums.items()}


def check_network_settings(algo, learning_rates=("actor_lr", "critic_lr")) -> None:
    """The rules every learner here shares: the discount, its learning rates, hidden widths and
    gradient-norm cap."""
    check = check_value
    check(0 < algo.gamma <= 1, "algo.gamma", algo.gamma, "the discount must be in (0, 1]")
    for key in learning_rates:
        check(algo[key] > 0, f"algo.{key}", algo[key], "a learning rate must be > 0")
    for key in ("actor_hidden", "critic_hidden"):
        check(len(algo[key]) >= 1 and all(w >= 1 for w in algo[key]), f"algo.{key}", list(algo[key]),
              "give at least one hidden layer width, each >= 1")
    check(algo.max_grad_norm is None or algo.max_grad_norm > 0, "algo.max_grad_norm", algo.max_grad_norm,
          "use a norm > 0, or null for no clipping")


def check_replay_settings(cfg) -> None:
    """An off-policy learner's rules: no Lagrangian baseline (an on-policy objective), the Polyak
    rate, the replay sizes and updates per iteration."""
    algo, check = cfg.algo, check_value
    check(as_str(cfg.safety.strategy) != "lagrangian", "safety", "lagrangian",
          f"the Lagrangian baseline trains an on-policy learner's objective, and algo={algo.name} is off-policy; "
          "use algo=mappo or algo=ippo with safety=lagrangian, or safety=soft|hard with this algorithm")
    check(0 < algo.tau <= 1, "algo.tau", algo.tau, "the Polyak rate must be in (0, 1]")
    for key in ("batch_size", "buffer_size"):
        check(algo[key] >= 1, f"algo.{key}", algo[key], "it must be >= 1")
    check(algo.updates_per_iteration >= 0, "algo.updates_per_iteration", algo.updates_per_iteration,
          "it must be >= 0")


def check_no_ou_noise(algo, explores_by: str) -> None:
    """A learner without the OU noise keeps ``algo.noise`` null (the key is there so that setting it
    fails with this message, not a missing key)."""
    check_value(algo.noise is None, "algo.noise", algo.noise,
                f"algo={algo.name} explores by {explores_by}; drop algo.noise (it places maddpg's and iddpg's OU "
                "noise)")


SYNC_FREE_DEVICES = ("cuda",)  # where a non-finite loss is skipped without a host read (GuardedSteps)


class GuardedSteps:
    """A learner's optimizer steps, each skipped when its loss is not finite.

    On the CPU the check is a host read per step (the step is skipped before its backward). On a
    device of ``SYNC_FREE_DEVICES`` it stays on the device: the optimizers are fused Adam, whose
    kernel skips a step (moments, step count, parameters) where ``found_inf`` is set, the Polyak
    update's rate is masked to 0 there, and the counts are read once an iteration
    (:meth:`counts`). A skipped step leaves every parameter, moment and target bit for bit.
    """

    def __init__(self, device):
        self.device = torch.device(device)
        self.on_device = self.device.type in SYNC_FREE_DEVICES
        self.optimizers: list[torch.optim.Adam] = []  # every optimizer made by :meth:`adam`
        self.done = torch.zeros((), dtype=torch.long, device=self.device)
        self.skipped = torch.zeros((), dtype=torch.long, device=self.device)

    def adam(self, params, lr: float) -> torch.optim.Adam:
        """Adam over ``params``, fused where the skip stays on the device."""
        optim = torch.optim.Adam(params, lr=lr, fused=True if self.on_device else None)
        self.optimizers.append(optim)
        return optim

    def check(self, *losses: Tensor) -> Tensor | bool:
        """Whether this step goes ahead: a device bool tensor off the CPU, else a Python bool
        (False: the step is counted as skipped and the caller skips its backward)."""
        ok = torch.stack([torch.isfinite(loss.detach()).all() for loss in losses]).all()
        if self.on_device:
            return ok
        if not bool(ok):
            self.skipped += 1
            log.warning("non-finite loss (%s): update skipped", ", ".join(f"{float(x.detach()):.4g}" for x in losses))
            return False
        return True

    def step(self, ok: Tensor | bool, optimizers, target_update=None) -> None:
        """Step the optimizers (and the Polyak update), where ``ok``."""
        if ok is True:
            for optim in optimizers:
                optim.step()
            if target_update is not None:
                target_update.step()
            self.done += 1
            return
        bad = (~ok).float()
        for optim in optimizers:
            optim.grad_scale, optim.found_inf = None, bad  # fused Adam's own skip
            optim.step()
        if target_update is not None:
            rate = 1 - target_update.eps
            target_update.eps = 1 - rate * ok.float()  # lerp by 0 where skipped: the target unchanged
            try:
                target_update.step()
            finally:
                target_update.eps = 1 - rate
        self.done += ok.long()
        self.skipped += bad.long()

    def counts(self) -> tuple[int, int]:
        """(steps done, steps skipped), read once; resets them for the next update."""
        done, skipped = int(self.done), int(self.skipped)
        if self.on_device and skipped:
            log.warning("%d non-finite losses this update: those steps skipped", skipped)
        self.done.zero_()
        self.skipped.zero_()
        return done, skipped
