"""Where a safe step's time goes: ``python -m safe_torchrl.bench.profile [--quick] [--write]``.

Section "Profile of the safe collector step": a policy (untrained MADDPG actor, OU noise, soft
layer) stepped on navigation as a collector does, at 3 agents x 60 and 600 envs (per-pair
model, every pair's rows) and 20 agents x 100 envs (pairwise model, 4 nearest rows). Each stage
of the layer is timed by wrapping the function that does it (exclusive wall time: a stage's
callees are counted in their own rows); the ops column counts the torch ops one layer call
dispatches (``torch.profiler``, in a separate pass), which is what the time of tiny problems
follows. Section "Profile of the differentiable actor update": one MADDPG actor update with
and without the soft layer in the loss, and the layer's forward alone, so the rest is its backward.

With ``--write`` each section replaces its own ``## <title>`` in ``docs/BENCHMARKS.md``.
"""
from __future__ import annotations

import importlib
import os
import statistics
import sys
import time
from collections import defaultdict

import torch

from safe_torchrl.bench.projection import _small_constraint_model, actor_update_inputs, run_sections

# (label, "module:attribute" or "module:Class.attribute") of the functions each stage is, in step order.
STAGES = [
    ("constraint rows and signals", ["safe_torchrl.constraints:CollisionAvoidance.rows",
                                     "safe_torchrl.constraints:CollisionAvoidance.signal"]),
    ("constraint-model forward", ["safe_torchrl.safety.model:ConstraintModel.sensitivities",
                                  "safe_torchrl.safety.pairwise:PairwiseConstraintModel.sensitivities"]),
    ("linearization (rows G a <= h)", ["safe_torchrl.safety.layer:linearize",
                                       "safe_torchrl.safety.layer:SafetyLayer.linearized_constraints"]),
    ("projection: input checks, safe-action split", ["safe_torchrl.safety.layer:project",
                                                     "safe_torchrl.safety.projection:_solve_unsafe_only"]),
    ("solver: problem set-up", ["safe_torchrl.safety.solvers.problem:Problem.build"]),
    ("solver: few-row active-set stage", ["safe_torchrl.safety.solvers.cascade:few_rows_stage"]),
    ("solver: interior point", ["safe_torchrl.safety.solvers.interior_point:InteriorPoint.__init__",
                                "safe_torchrl.safety.solvers.interior_point:InteriorPoint.run",
                                "safe_torchrl.safety.solvers.interior_point:InteriorPoint.keep"]),
    ("solver: polish and KKT checks", ["safe_torchrl.safety.solvers.cascade:_checkpoint",
                                       "safe_torchrl.safety.solvers.cascade:polish"]),
    ("solver: infeasibility certificate", ["safe_torchrl.safety.solvers.interior_point:InteriorPoint.certify"]),
    ("solver: final row check, fallback, status", ["safe_torchrl.safety.solvers.batched:solve",
                                                  "safe_torchrl.safety.solvers.batched:solve_float64",
                                                  "safe_torchrl.safety.solvers.cascade:_cascade"]),
    ("layer: shape check, telemetry, TensorDict I/O", ["safe_torchrl.safety.layer:SafetyLayer.forward",
                                                      "safe_torchrl.safety.layer:SafetyLayer.check_shapes"]),
]


class StageTimer:
    """Exclusive wall time per stage, by wrapping functions in place (undone by :meth:`restore`)."""

    def __init__(self, stages=STAGES):
        self.seconds = defaultdict(float)
        self._stack, self._patches = [], []
        for label, targets in stages:
            for target in targets:
                self._wrap(label, target)

    def _wrap(self, label: str, target: str) -> None:
        module_name, path = target.split(":")
        owner = importlib.import_module(module_name)
        *owners, attr = path.split(".")
        for name in owners:
            owner = getattr(owner, name)
        raw = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
        fn = raw.__func__ if isinstance(raw, classmethod) else raw
        timer = self

        def timed(*args, **kwargs):
            start = time.perf_counter()
            timer._stack.append(0.0)  # time spent in timed callees
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                inner = timer._stack.pop()
                timer.seconds[label] += elapsed - inner
                if timer._stack:
                    timer._stack[-1] += elapsed

        setattr(owner, attr, classmethod(timed) if isinstance(raw, classmethod) else timed)
        self._patches.append((owner, attr, raw))

    def restore(self) -> None:
        for owner, attr, raw in reversed(self._patches):
            setattr(owner, attr, raw)
        self._patches.clear()


def _policy_and_env(n_agents: int, num_envs: int, init: str, model, constraint, policy: str = "actor"):
    """``policy``: "actor" (an untrained MADDPG actor) or "goal" (straight at each agent's goal,
    :class:`~safe_torchrl.bench.gpu.GoalSeeking`: agents that start close push into each other)."""
    from tensordict.nn import TensorDictModule

    from safe_torchrl import keys
    from safe_torchrl.bench.gpu import GoalSeeking
    from safe_torchrl.envs import make_env
    from safe_torchrl.exploration import OrnsteinUhlenbeckNoise
    from safe_torchrl.algorithms.common import make_actor
    from safe_torchrl.safety.layer import SafetyLayer

    env = make_env(num_envs, seed=0, init=init, n_agents=n_agents)
    torch.manual_seed(0)
    actor = make_actor(n_agents, env.observation_spec[("agents", "observation")].shape[-1], 2, [100, 100]) \
        if policy == "actor" else TensorDictModule(GoalSeeking(sigma=0.0), in_keys=[keys.OBSERVATION],
                                                   out_keys=[keys.ACTION])
    noise = OrnsteinUhlenbeckNoise(sigma_init=0.3, sigma_end=0.3)
    layer = SafetyLayer(model, constraint, soft=True, decay=0.5, error_margin=0.02)
    return env, actor, noise, layer


def profile_step(n_agents: int, num_envs: int, init: str, model, constraint, steps: int,
                 policy: str = "actor") -> dict:
    """ms per step of the env, the actor + noise and the layer (median over ``steps``), the layer's
    stages (mean ms per step), its ops per call and the instances reaching the solver per step."""
    from torch.profiler import ProfilerActivity, profile
    from torchrl.envs.utils import step_mdp

    from safe_torchrl import keys

    env, actor, noise, layer = _policy_and_env(n_agents, num_envs, init, model, constraint, policy)
    td = env.reset()
    times = defaultdict(list)
    inputs = []
    with torch.no_grad():
        for step in range(10 + steps):
            start = time.perf_counter()
            td = noise(actor(td))
            mid = time.perf_counter()
            inputs.append(td.clone())
            td = layer(td)
            end = time.perf_counter()
            td = env.step(td)
            after = time.perf_counter()
            if step >= 10:
                times["actor + noise"].append(mid - start)
                times["layer"].append(end - mid)
                times["env step"].append(after - end)
            td = step_mdp(td)
        inputs = inputs[10:]
        timer = StageTimer()
        try:
            for x in inputs:
                layer(x.clone())
        finally:
            timer.restore()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for x in inputs[:5]:
                layer(x.clone())
        ops = sum(e.count for e in prof.key_averages()) / 5
        changed = statistics.mean(float((layer(x.clone())[keys.INTERVENTION] > 0).sum()) for x in inputs)
    ms = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    stages = {label: timer.seconds[label] / len(inputs) * 1e3 for label, _ in STAGES}
    return {"ms": ms, "stages": stages, "ops": ops, "changed": changed}


def _twenty_agent_model():
    from safe_torchrl.constraints import CollisionAvoidance
    from safe_torchrl.envs import make_env
    from safe_torchrl.safety.data import collect_random_transitions
    from safe_torchrl.safety.fit import fit_constraint_model

    data = collect_random_transitions(make_env(100, max_steps=50, seed=1), 100, 50)
    model, _ = fit_constraint_model(data, CollisionAvoidance(3, 0.33), kind="pairwise", hidden=64, drift=True,
                                    epochs=2, threads=None, progress=False)
    return model, CollisionAvoidance(20, 0.33, agent_radius=0.15, neighbours_k=4)


def collector_step_profile(args) -> tuple[str, str]:
    """The collector-step profile section."""
    from safe_torchrl.bench.projection import _command

    steps = 10 if args.quick else 40
    model, constraint = _small_constraint_model()
    cases = [(3, 60, "safe", model, constraint, "actor"), (3, 600, "safe", model, constraint, "actor"),
             (3, 600, "unsafe", model, constraint, "actor"), (3, 100, "unsafe", model, constraint, "goal")]
    if not args.quick:
        cases.append((20, 100, "safe", *_twenty_agent_model(), "actor"))
    results = []
    for n_agents, num_envs, init, m, c, policy in cases:
        r = profile_step(n_agents, num_envs, init, m, c, steps, policy)
        label = init + (", goal-seeking" if policy == "goal" else "")
        results.append((n_agents, num_envs, label, r))
        print(f"  {n_agents} agents x {num_envs} envs ({label}): layer {r['ms']['layer']:.2f} ms, "
              f"env {r['ms']['env step']:.2f} ms, {r['ops']:.0f} ops", file=sys.stderr, flush=True)
    head = [f"{n} agents x {e} envs ({i})" for n, e, i, _ in results]
    lines = [
        f"Command: `{_command(args).replace('bench.projection', 'bench.profile')}`; torch threads="
        f"{torch.get_num_threads()}; load average before the run {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores.  ",
        f"Stepped as a collector steps ({steps} steps after 10 of warm-up), untrained actor (goal-seeking: each "
        "action points at the agent's goal, the agents starting close push into each other), OU noise sigma 0.3, "
        "soft layer with our rows (decay 0.5, reserve 0.02); 3 agents: per-pair model, every ordered pair "
        "(K = 6); 20 agents: pairwise model fitted on 3 agents, 4 nearest rows (K = 80). Step times are medians; "
        "stage times are exclusive means (each function's own time, its timed callees in their rows), "
        "ms per step.",
        "",
        "| ms per step | " + " | ".join(head) + " |",
        "|---|" + "---|" * len(results),
    ]
    for key in ("env step", "actor + noise", "layer"):
        lines.append(f"| **{key}** | " + " | ".join(f"{r['ms'][key]:.2f}" for *_, r in results) + " |")
    for label, _ in STAGES:
        lines.append(f"| {label} | " + " | ".join(
            f"{r['stages'][label]:.3f} ({r['stages'][label] / max(sum(r['stages'].values()), 1e-12):.0%})"
            for *_, r in results) + " |")
    lines.append("| torch ops per layer call | " + " | ".join(f"{r['ops']:.0f}" for *_, r in results) + " |")
    lines.append("| actions changed per step | " + " | ".join(
        f"{r['changed']:.1f} of {e}" for _, e, _, r in results) + " |")
    return "Profile of the safe collector step", "\n".join(lines)


def actor_update_profile(args) -> tuple[str, str]:
    """The differentiable actor-update profile section."""
    from safe_torchrl import keys
    from safe_torchrl.bench.projection import _command, _time
    from safe_torchrl.algorithms.maddpg import make_loss
    from safe_torchrl.safety.layer import SafetyLayer

    model, constraint = _small_constraint_model()
    reps = 3 if args.quick else 7
    rows = []
    for batch in (128, 1024):
        data, actor, critic = actor_update_inputs(batch)
        layer = SafetyLayer(model, constraint, soft=True, differentiable=True)
        plain, safe = make_loss(actor, critic, gamma=0.99), make_loss(actor, critic, gamma=0.99,
                                                                   action_projection=layer)

        def update(loss):
            return lambda: loss.loss_actor(data.clone())[0].backward()

        # The layer's forward as the loss calls it: batch x 3 joint actions, each needing grad.
        joint = data.clone().unsqueeze(-1).expand(batch, 3).reshape(-1).clone()
        joint.set(keys.ACTION, joint[keys.ACTION].detach().requires_grad_())

        def layer_forward():
            layer(joint.clone())

        cells = {"none": [], "safe": [], "layer": []}
        for _ in range(reps):  # interleaved
            cells["none"].append(_time(update(plain), 1) * 1e3)
            cells["safe"].append(_time(update(safe), 1) * 1e3)
            cells["layer"].append(_time(layer_forward, 1) * 1e3)
        med = {k: statistics.median(v) for k, v in cells.items()}
        rows.append((batch, med, cells))
        print(f"  actor update batch {batch}: none {med['none']:.1f} ms, safe {med['safe']:.1f} ms, "
              f"layer forward {med['layer']:.1f} ms", file=sys.stderr, flush=True)
    lines = [
        f"Command: `{_command(args).replace('bench.projection', 'bench.profile')}`; torch threads="
        f"{torch.get_num_threads()}; medians of {reps} interleaved repetitions (none, safe, layer, none, ...).  ",
        "One MADDPG actor update (`loss_actor` + backward; 3 agents, actors 100x100, critics 500x500, untrained) "
        "on `init=unsafe` start states with uniform replay actions; `safe` projects each critic's joint action "
        "through the soft layer (`safety.differentiable=true`: batch x 3 projections). `layer forward` is the "
        "layer alone on those batch x 3 joint actions (with grad); the rest of the extra time is its backward.",
        "",
        "| batch | update, no projection ms | update, with the layer ms | ratio | layer forward ms | "
        "extra time in the layer's backward ms |",
        "|---|---|---|---|---|---|",
    ]
    for batch, med, _ in rows:
        extra = med["safe"] - med["none"] - med["layer"]
        lines.append(f"| {batch} | {med['none']:.1f} | {med['safe']:.1f} | {med['safe'] / med['none']:.2f}x | "
                     f"{med['layer']:.1f} | {extra:.1f} |")
    return "Profile of the differentiable actor update", "\n".join(lines)


SECTIONS = [collector_step_profile, actor_update_profile]


def main(argv=None) -> None:
    run_sections(SECTIONS, argv, __doc__.splitlines()[0], "fewer steps and repetitions, 3 agents only")

if __name__ == "__main__":
    main()
