"""The safety layer's step on a GPU: ``python -m safe_torchrl.bench.gpu [--quick] [--device cuda] [--write]``.

Section "The layer's step on CUDA": navigation with 3 agents, rolled out step by step (TorchRL's
``env.rollout``) at 100, 600 and 4096 envs, on two policies: a goal-seeking one with exploration
noise at the unsafe start (agents start close and push towards goals through each other: the
layer acts on most steps, and the interior point runs) and an untrained MADDPG actor at the safe
start. Per env step, in milliseconds: no layer; the hard and soft layers with the solver's
default options (on CUDA the fixed schedule, no host sync); the soft layer with the fixed
schedule's exit reads (``no_sync_exit_reads``: one host read a stage, stopping once every
instance has finished); the soft layer on the cascade run on the GPU (it keeps only the
unfinished instances for each stage, reading the host at each); and, on the CPU, the same soft
layer on the CPU's cascade. Variants are interleaved over ``--reps`` passes (best kept);
CUDA timings synchronize before reading the clock.

``--device cpu`` runs the same measurement with the CUDA path forced on the CPU
(``cascade_devices=()``): a check of the script, and of the fixed schedule's cost in ops.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import time

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from safe_torchrl.bench.projection import _small_constraint_model, publish

TITLE = "The layer's step on CUDA"


class GoalSeeking(torch.nn.Module):
    """Each agent's action: towards its goal (the paper observation's relative goal, slice 4:6),
    clipped to the box, plus Gaussian exploration noise of ``sigma`` (clipped again)."""

    def __init__(self, gain: float = 2.0, sigma: float = 0.3):
        super().__init__()
        self.gain, self.sigma = gain, sigma

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        towards = (self.gain * observation[..., 4:6]).clamp(-1, 1)
        return (towards + self.sigma * torch.randn_like(towards)).clamp(-1, 1)


def _policy(kind: str, env, device: str):
    from safe_torchrl import keys
    from safe_torchrl.algorithms.common import make_actor

    if kind == "goal-seeking, noise":
        return TensorDictModule(GoalSeeking(), in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])
    torch.manual_seed(0)
    n_agents, obs = env.observation_spec[keys.OBSERVATION].shape[-2:]
    return make_actor(n_agents, obs, 2, [100, 100]).to(device)


@contextlib.contextmanager
def _options(**changes):
    """The solver's default options with ``changes``, for the block (restored after)."""
    from safe_torchrl.safety.solvers import batched

    before = batched.OPTIONS
    batched.OPTIONS = dataclasses.replace(before, **changes)
    try:
        yield
    finally:
        batched.OPTIONS = before


def _ms_per_step(env, policy, steps: int, device: str) -> float:
    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    sync()
    start = time.perf_counter()
    env.rollout(steps, policy=policy, break_when_any_done=False)
    sync()
    return (time.perf_counter() - start) / steps * 1e3


def layer_step(args) -> tuple[str, str]:
    from safe_torchrl.envs import make_env
    from safe_torchrl.safety.layer import SafetyLayer

    device = args.device
    model, constraint = _small_constraint_model()
    sizes = (100,) if args.quick else (100, 600, 4096)
    steps = 10 if args.quick else 50
    forced = {} if device.startswith("cuda") else {"cascade_devices": ()}  # the CUDA path, on this device
    variants = {  # name: (layer kwargs or None, solver options, device)
        "none": (None, {}, device),
        "hard": ({"soft": False}, forced, device),
        "soft": ({"soft": True}, forced, device),
        "soft, exit reads": ({"soft": True}, {**forced, "no_sync_exit_reads": True}, device),
        "soft, CPU cascade": ({"soft": True}, {}, "cpu"),
    }
    if device.startswith("cuda"):  # the cascade on the GPU: it compacts, with a host read per stage
        variants["soft, cascade on CUDA"] = ({"soft": True}, {"cascade_devices": ("cpu", "cuda")}, device)
    rows = []
    for policy_kind, init in (("goal-seeking, noise", "unsafe"), ("untrained actor", "safe")):
        for num_envs in sizes:
            envs = {d: make_env(num_envs, seed=0, init=init, device=d) for d in {device, "cpu"}}
            policies = {}
            for name, (kwargs, _, d) in variants.items():
                parts = [_policy(policy_kind, envs[d], d)]
                if kwargs is not None:
                    parts.append(SafetyLayer(model, constraint, **kwargs).to(d))
                policies[name] = TensorDictSequential(*parts)
            best = {name: float("inf") for name in variants}
            for rep in range(args.reps + 1):  # the first pass warms up
                for name, (_, options, d) in variants.items():
                    torch.manual_seed(rep)
                    with _options(**options):
                        ms = _ms_per_step(envs[d], policies[name], steps, d)
                    if rep:
                        best[name] = min(best[name], ms)
            print(f"  {policy_kind} {init} {num_envs} envs: " + ", ".join(f"{k} {v:.2f} ms" for k, v in best.items()),
                  file=sys.stderr, flush=True)
            rows.append((policy_kind, init, num_envs, best))
    name = torch.cuda.get_device_name() if device.startswith("cuda") else "CPU, CUDA path forced"
    lines = [
        f"Command: `python -m safe_torchrl.bench.gpu --device {device} --reps {args.reps}"
        f"{' --quick' if args.quick else ''}{' --write' if args.write else ''}`; device: {name}; "
        f"torch threads {torch.get_num_threads()}.  ",
        f"Navigation, 3 agents, {steps}-step rollouts; per-pair constraint model fitted on a small random data set "
        "(margin 0.33). Cells: ms per env step (policy + layer + env), best of the passes; in brackets, the ratio "
        "to no layer.",
        "",
        "| policy | start | envs | " + " | ".join(variants) + " |",
        "|---|---|---|" + "---|" * len(variants),
    ]
    for policy_kind, init, num_envs, best in rows:
        none = best["none"]
        lines.append(f"| {policy_kind} | {init} | {num_envs} | " + " | ".join(
            f"{v:.2f}" + ("" if k == "none" else f" ({v / none:.1f}x)") for k, v in best.items()) + " |")
    return TITLE, "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="cuda (default), cuda:1, ... or cpu (the CUDA path forced)")
    parser.add_argument("--quick", action="store_true", help="100 envs, 10 steps")
    parser.add_argument("--reps", type=int, default=3, help="timed passes per variant (best kept)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--write", action="store_true", help=f"replace '## {TITLE}' in docs/BENCHMARKS.md")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: this machine has no CUDA device; use --device cpu for the forced path")
    torch.set_num_threads(args.threads)
    publish(*layer_step(args), args.write)


if __name__ == "__main__":
    main()
