"""Safe multi-agent training: the loop, readable top to bottom, shared by every algorithm.

collect ``env.num_envs`` episodes in parallel (one block of the paper's schedule)
-> metrics -> the learner's own update (:mod:`safe_torchrl.algorithms`: MADDPG and IDDPG
from a replay buffer of executed transitions, MAPPO and IPPO from the rollout itself) -> log.
Then a test phase without exploration noise, safety layer on. Everything lands in the run directory: metrics.json (also on failure, with
the error), the CSV/tensorboard/wandb log, weights and plots.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import subprocess
import time
import traceback
import uuid
from dataclasses import asdict
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers import get_logger
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from safe_torchrl import keys
from safe_torchrl.atomic import atomic_write, file_sha256
from safe_torchrl.algorithms import display_name
from safe_torchrl.builders import build_contact_counter, build_env, build_parts, constraint_model_config
from safe_torchrl.rundir import LOCK, RunClaim
from safe_torchrl.checkpoint import CHECKPOINT, CheckpointError, rng_from_tensors, rng_to_tensors, save_checkpoint
from safe_torchrl.config import as_str, flatten, ignored_safety_keys, validate
from safe_torchrl.errors import RunOutputError, SafeTorchRLError, Terminated, TrainingDiverged
from safe_torchrl.exploration import OrnsteinUhlenbeckNoise
from safe_torchrl.obstacles import STATIC_KINDS
from safe_torchrl.metrics import EpisodeTracker, Episodes, StepRates, collected_steps, first_episode_mask, summarize
from safe_torchrl.plots import PLOTS, plot_training
from safe_torchrl.resume import check_resumable, load_resumable
from safe_torchrl.safety.store import save_constraint_model
from safe_torchrl.seeding import get_rng_state, rng_preserved, seed_everything, set_rng_state, test_seed

log = logging.getLogger(__name__)


class Trainer:
    """Builds every part from a config and runs training and the test phase."""

    def __init__(self, cfg: DictConfig, run_dir: str | Path):
        validate(cfg)
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_id: str | None = None  # which run this is: in metrics.json and every checkpoint (safe_torchrl.rundir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        # The one seeding block. Everything below draws from these streams, except the
        # constraint-model fit and the test phase, which run under rng_preserved().
        seed_everything(cfg.seed)
        self.device = torch.device(cfg.device)
        self.strategy = as_str(cfg.safety.strategy)
        env_cfg = cfg.env
        self.iterations = math.ceil(cfg.episodes / env_cfg.num_envs)
        self.frames_per_batch = env_cfg.num_envs * env_cfg.max_steps
        self.by_episodes = as_str(cfg.collection) == "episodes"  # each block: one episode per env

        parts = build_parts(cfg)  # every part, wired (safe_torchrl/builders.py)
        self.parts = parts
        self.env, self.snapshot, self.policy = parts.env, parts.snapshot, parts.policy
        self.safety_layer = parts.safety.layer
        fitted = parts.safety.fitted
        self.fit_report, self.model_path = (fitted.report, fitted.path) if fitted else (None, None)
        self.learner = parts.learner
        self.actor = self.learner.actor
        self.logger = get_logger(as_str(cfg.logger), logger_name=str(self.run_dir), experiment_name="log")
        self.logger.log_hparams(flat_config(cfg))
        self.history: list[dict] = []
        self.faults = {"nonfinite_updates": 0, "checkpoint_failures": 0, "projection_approximate": 0,
                       "projection_unsolved": 0}
        self.train_rates = StepRates()
        self.tracker = EpisodeTracker(env_cfg.num_envs, contacts=build_contact_counter(cfg))
        self.all_episodes = Episodes()
        self.start_iteration = 0  # > 0 once restored from a checkpoint
        self.faults_at_start: dict = {}  # the counts restored from a checkpoint (this process's are the rest)
        self._resumed: dict | None = None  # what train() restores once its collector exists

    def count_projection_faults(self) -> None:
        """Add the safety layer's projections since the last call whose optimality was not certified
        (``approximate``: rows met) or that were neither solved nor proved infeasible (``unsolved``)
        to the fault counters, and warn about the latter."""
        if self.safety_layer is None:
            return
        counts = self.safety_layer.pop_status_counts()
        for status in ("approximate", "unsolved"):
            self.faults[f"projection_{status}"] = self.faults.get(f"projection_{status}", 0) + counts[status]
        if counts["unsolved"]:
            log.warning("%d hard projections neither solved nor proved infeasible: the safety.infeasible fallback "
                        "(%s) was executed", counts["unsolved"], as_str(self.cfg.safety.infeasible))

    # -- training -------------------------------------------------------------
    def train(self) -> Episodes:
        cfg = self.cfg
        remaining = self.iterations - self.start_iteration
        if remaining <= 0:
            return self.all_episodes
        collector = Collector(self.env, self.policy, frames_per_batch=self.frames_per_batch,
                              total_frames=remaining * self.frames_per_batch, device=self.device,
                              reset_at_each_iter=self.by_episodes)
        if collector.policy is not self.policy:  # a copy would not see the noise annealing or the updates
            collector.shutdown()
            raise RuntimeError(f"the collector copied the policy (some parameter or buffer is not on "
                               f"device={cfg.device}); the exploration schedule would not reach it")
        if self._resumed is not None:
            # Building the collector reset the env (which put the saved state back) and ran the
            # policy once on it, stepping the exploration process and the streams: restore both now.
            self.learner.load_state_dict(self._resumed["learner"])
            set_rng_state(rng_from_tensors(self._resumed["rng"]))
            self._resumed = None
        per = cfg.env.num_envs
        bar = tqdm(total=self.iterations, initial=self.start_iteration, disable=not cfg.progress,
                   desc=f"{self.strategy} {display_name(cfg.algo.name)}, iterations of {per} episodes", unit="it")
        # With the bar on, the per-iteration lines go to train.log only, and other log lines
        # (torchrl's, ours) are written above the bar instead of through it.
        quiet = console_quiet(ITERATION_LOG) if cfg.progress else contextlib.nullcontext()
        redirect = logging_redirect_tqdm(loggers=[logging.getLogger(), logging.getLogger("torchrl")]) \
            if cfg.progress else contextlib.nullcontext()
        with quiet, redirect:
            return self._loop(collector, bar)

    def _loop(self, collector: Collector, bar) -> Episodes:
        cfg = self.cfg
        try:
            self.learner.begin(self.start_iteration)
            for iteration, batch in enumerate(collector, start=self.start_iteration):
                if self.by_episodes:  # the block began with a reset: keep each env's first episode
                    batch.set(keys.COLLECTED, first_episode_mask(batch).to(batch.device))
                episodes = self.tracker.update(batch, batch.get(keys.COLLECTED, None))
                self.all_episodes.extend(episodes)
                rates = StepRates().add(collected_steps(batch))  # this batch's step rates, once
                self.train_rates.merge(rates)
                self.count_projection_faults()
                update = self.learner.update(batch, iteration)  # the algorithm's whole update
                self.faults["nonfinite_updates"] += update.nonfinite
                self.faults["updates_done"] = self.faults.get("updates_done", 0) + update.steps
                row = {"iteration": iteration, "frames": (iteration + 1) * self.frames_per_batch,
                       **summarize(episodes, "train"), **{f"train/{k}": v for k, v in rates.rates().items()},
                       "train/collisions_cumulative": sum(self.all_episodes.collisions),
                       "train/episodes_cumulative": len(self.all_episodes),
                       **{f"train/{k}": v for k, v in update.logs.items()}}
                if self.periodic_test_due(iteration):
                    row.update(self.periodic_test())
                self.history.append(row)
                self._log(row, row["frames"])
                if cfg.checkpoint_every and (iteration + 1) % cfg.checkpoint_every == 0:
                    self.save_checkpoint(iteration + 1)
                iteration_log.info("%s", iteration_line(row, self.iterations, cfg.env.num_envs))
                bar.update(1)
                bar.set_postfix(reward=f"{row.get('train/reward_mean', float('nan')):.1f}",
                                collisions_so_far=row["train/collisions_cumulative"])
        finally:
            bar.close()
            collector.shutdown()
        return self.all_episodes

    # -- checkpoints -----------------------------------------------------------
    def save_checkpoint(self, iterations_done: int) -> None:
        """Everything the rest of the run depends on, at an iteration boundary (safe_torchrl.checkpoint)."""
        start = time.time()
        payload = {
            "iterations_done": iterations_done, "run_id": self.run_id,
            "config": OmegaConf.to_container(self.cfg, resolve=True, enum_to_str=True),
            **self.learner.state_dict(),  # modules, optimizers, buffer
            "rng": rng_to_tensors(get_rng_state()),
            "env": self.snapshot.state(), "tracker": self.tracker.state_dict(),
            "episodes": asdict(self.all_episodes), "train_rates": asdict(self.train_rates),
            "history": self.history, "faults": dict(self.faults)}
        try:
            path = save_checkpoint(self.run_dir, payload)
        except OSError as error:  # e.g. a full disk: the run goes on, the previous checkpoint stays
            self.faults["checkpoint_failures"] += 1
            log.error("writing the checkpoint after iteration %d failed (%s); the previous one is kept",
                      iterations_done, error)
            return
        log.debug("checkpoint %s (%d iterations) written in %.2fs", path, iterations_done, time.time() - start)

    def restore(self, payload: dict) -> None:
        """Continue from a checkpoint: the next :meth:`train` call runs the iterations left."""
        learner_state = {k: payload[k] for k in ("modules", "optimizers", "buffer")}
        self.learner.load_state_dict(learner_state)
        self.snapshot.restore(payload["env"])
        self.tracker.load_state_dict(payload["tracker"])
        episodes = payload["episodes"]
        if "steps" not in episodes:  # a checkpoint from before episode lengths: theirs are unknown
            episodes = {**episodes, "steps": [-1] * len(episodes["reward"])}
        self.all_episodes = Episodes(**episodes)
        self.train_rates = StepRates(**payload["train_rates"])
        self.history, self.faults = list(payload["history"]), dict(payload["faults"])
        self.faults_at_start = dict(self.faults)
        self.start_iteration = payload["iterations_done"]
        self._resumed = {"rng": payload["rng"], "learner": learner_state}

    def _log(self, row: dict, step: int) -> None:
        """Every scalar of ``row`` at ``step`` (collected frames, TorchRL's examples' convention)."""
        if self.logger is None:
            return
        for name, value in row.items():
            if name not in ("iteration", "frames"):
                self.logger.log_scalar(name, float(value), step=step)

    # -- test ------------------------------------------------------------------
    def test(self, num_episodes: int | None = None) -> dict[str, float]:
        """The ``test/*`` metrics of ``num_episodes`` (default ``test_episodes``) episodes in
        parallel, no exploration noise, safety layer on."""
        num_episodes = self.cfg.test_episodes if num_episodes is None else num_episodes
        if num_episodes == 0:
            return summarize(Episodes(), "test")
        return evaluation_metrics(self.cfg, evaluation_rollout(self.cfg, self.actor, self.safety_layer, num_episodes))

    def periodic_test_due(self, iteration: int) -> bool:
        every = self.cfg.test_every
        if every is None:
            every = math.ceil(self.iterations / 4)
        return every > 0 and (iteration + 1) % every == 0

    def periodic_test(self) -> dict[str, float]:
        """The short test during training, as ``test/*`` metrics (its own streams: training is
        unchanged by it)."""
        return self.test(self.cfg.test_episodes_periodic)

    # -- outputs ---------------------------------------------------------------
    def weight_savers(self) -> dict:
        """Each weights file's name and what writes it (each tried on its own: one failing write
        does not keep the others from being written, or from being named)."""
        savers = {}
        for name, module in (("actor.pt", self.learner.actor), ("critic.pt", self.learner.critic)):
            savers[name] = lambda name=name, state=module.state_dict(): atomic_write(
                self.run_dir / name, lambda f: torch.save(state, f))
        layer = self.safety_layer
        if layer is not None and layer.model is not None:
            savers["constraint_model.pt"] = lambda: save_constraint_model(
                self.run_dir / "constraint_model.pt", layer.model, constraint_model_config(self.cfg), self.fit_report)
        if layer is not None:
            for constraint, model, fitted in zip(layer.static_constraints, layer.static_models,
                                                 self.parts.safety.static):
                name = f"constraint_model_{constraint.kind}.pt"
                savers[name] = lambda name=name, model=model, kind=constraint.kind, report=fitted.report: \
                    save_constraint_model(self.run_dir / name, model, constraint_model_config(self.cfg, kind), report)
        return savers


ITERATION_LOG = "safe_torchrl.iterations"
iteration_log = logging.getLogger(ITERATION_LOG)


def iteration_line(row: dict, iterations: int, episodes_per_iteration: int) -> str:
    """One iteration, for train.log (and the console without a progress bar)."""
    parts = [f"iteration {row['iteration'] + 1}/{iterations} ({episodes_per_iteration} episodes each, "
             f"{row['train/episodes_cumulative']} so far)"]
    if "train/reward_mean" in row:
        parts.append(f"reward {row['train/reward_mean']:.1f} per episode")
        parts.append(f"collision pair-steps {row['train/collisions_total']} ({row['train/collisions_new']} new), "
                     f"{row['train/collisions_cumulative']} so far")
        parts.extend(f"{kind.replace('_', '-')} contacts {row[f'train/collisions/{kind}/total']} "
                     f"({row[f'train/collisions/{kind}/new']} new)" for kind in STATIC_KINDS
                     if f"train/collisions/{kind}/total" in row)
    parts.append(f"layer active on {row['train/intervention_rate']:.1%} of steps")
    if row.get("train/infeasible_step_rate"):
        parts.append(f"infeasible QP on {row['train/infeasible_step_rate']:.2%} of steps")
    if "train/exploration_sigma" in row:
        parts.append(f"noise sigma {row['train/exploration_sigma']:.3f}")
    if "train/lagrangian/lambda" in row:
        parts.append(f"lambda {row['train/lagrangian/lambda']:.3f} (episode cost {row['train/lagrangian/cost']:.2f})")
    if "test/reward_mean" in row:
        parts.append(f"periodic test: reward {row['test/reward_mean']:.1f}, {row['test/collisions_total']} collision "
                     "pair-steps")
    return "; ".join(parts)


@contextlib.contextmanager
def console_quiet(logger_name: str):
    """Keep ``logger_name``'s records off the console handlers (stream handlers that are not
    files) for the duration; the log file still gets them."""
    def keep(record: logging.LogRecord) -> bool:
        return not record.name.startswith(logger_name)

    handlers = [h for h in logging.getLogger().handlers
                if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)]
    for handler in handlers:
        handler.addFilter(keep)
    try:
        yield
    finally:
        for handler in handlers:
            handler.removeFilter(keep)


def summary_lines(metrics: dict, run_dir: Path) -> list[str]:
    """The end of a run, for a person: what happened in training and test, and where the files are."""
    def phase(name: str) -> str:
        p = "train/" if name == "training" else f"{name}/"
        if metrics.get(f"{p}episodes", 0) == 0:
            return f"{name:9s}no episodes"
        text = (f"{name:9s}{metrics[p + 'episodes']} episodes, reward {metrics[p + 'reward_mean']:.1f} per episode, "
                f"{metrics[p + 'collisions_total']} collision pair-steps ({metrics[p + 'collisions_new']} new, "
                f"{metrics[p + 'collisions_inherited']} inherited from overlapping starts)")
        for kind in STATIC_KINDS:
            if f"{p}collisions/{kind}/total" in metrics:
                text += (f", {kind.replace('_', '-')} contact-steps {metrics[f'{p}collisions/{kind}/total']} "
                         f"({metrics[f'{p}collisions/{kind}/new']} new)")
        if f"{p}intervention_rate" in metrics:
            text += (f", layer active on {metrics[p + 'intervention_rate']:.1%} of steps, infeasible QP in "
                     f"{metrics[p + 'infeasible_episode_fraction']:.1%} of episodes")
        return text

    timing = metrics.get("timing", {})
    split = ", ".join(f"{k.removesuffix('_s')} {v:.1f}s" for k, v in timing.items())
    files = sorted(p.name + ("/" if p.is_dir() else "") for p in run_dir.iterdir()
                   if not p.name.startswith(".") and p.name != LOCK)
    faults = {k: v for k, v in metrics.get("faults", {}).items() if v and k != "updates_done"}
    lines = [f"done in {metrics['wall_time_s']:.1f}s ({split})", phase("training"), phase("test")]
    if faults:
        lines.append(f"{'faults':9s}" + ", ".join(f"{k} {v}" for k, v in faults.items()) + " (see train.log)")
    lines.append(f"{'results':9s}{run_dir}/: {', '.join(files)}")
    return lines


def flat_config(cfg: DictConfig) -> dict[str, str | int | float | bool]:
    """The resolved config as one level of dotted keys of plain values (what every logger's
    log_hparams takes)."""
    flat = flatten(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
    return {k: v if isinstance(v, (int, float, bool, str)) else str(v) for k, v in flat.items()}


@torch.no_grad()
def evaluation_rollout(cfg: DictConfig, actor, safety_layer=None, num_episodes: int | None = None,
                       noise: float | None = None) -> TensorDictBase:
    """The test phase's rollout: ``num_episodes`` (default ``test_episodes``) envs in parallel
    for ``env.max_steps`` steps, no exploration noise, the safety layer (if any) after the actor;
    :func:`evaluation_metrics` counts each env's first episode. ``noise`` (diagnose's replay of
    the training condition): the actor samples (a stochastic policy) and OU noise of that sigma
    (theta 0.15) is added before the layer.

    Runs on its own streams (seed + 10000, :func:`~safe_torchrl.seeding.test_seed`) under
    rng_preserved(): the test phase neither depends on nor changes the training streams, and a
    saved run's test phase can be replayed from its config and weights alone."""
    with rng_preserved():
        seed_everything(test_seed(cfg.seed))
        num_envs = cfg.test_episodes if num_episodes is None else num_episodes
        env = build_env(cfg, num_envs=num_envs, seed=test_seed(cfg.seed), device=cfg.device)
        explore = [OrnsteinUhlenbeckNoise(sigma_init=noise, sigma_end=noise, device=cfg.device)] if noise else []
        policy = TensorDictSequential(actor, *explore, *([safety_layer] if safety_layer else []))
        with set_exploration_type(ExplorationType.RANDOM if noise else ExplorationType.DETERMINISTIC):
            rollout = env.rollout(cfg.env.max_steps, policy, break_when_any_done=False)
        env.close()
    return rollout


def evaluation_metrics(cfg: DictConfig, rollout: TensorDictBase) -> dict[str, float]:
    """The ``test/*`` metrics of a test rollout [E, T]: episode sums and step rates of each env's
    first episode, so ``test/episodes`` is E exactly (an env done early is not counted again)."""
    mask = first_episode_mask(rollout)
    tracker = EpisodeTracker(rollout.shape[0], contacts=build_contact_counter(cfg))
    episodes = tracker.update(rollout, mask)
    if len(episodes) != rollout.shape[0]:
        raise RuntimeError(f"the test rollout of {rollout.shape[1]} steps finished {len(episodes)} of "
                           f"{rollout.shape[0]} episodes; it must run env.max_steps steps")
    rates = StepRates().add(rollout[mask.to(rollout.device)])
    return {**summarize(episodes, "test"), **{f"test/{k}": v for k, v in rates.rates().items()}}


def train(cfg: DictConfig, run_dir: str | Path, *, resume: bool = False) -> dict:
    """Train, test and write every output to ``run_dir``; returns the metrics dict.

    ``wall_time_s`` is the whole call; ``timing`` splits it into ``setup_s`` (building
    everything, including fitting or waiting for the constraint model), ``train_s`` and
    ``test_s``. metrics.json is written whatever happens, and first: on an exception it records
    the status, the error and what was measured before it, then the error
    propagates. Weights and plots are saved after it; a failure to save either is
    recorded in metrics.json (``save_errors``) instead of losing the metrics.

    ``resume=True`` continues the run in ``run_dir`` from its checkpoint (refused, with the
    reason, when there is none, it is damaged, or ``cfg`` changes the run's meaning).
    """
    start = time.time()
    run_dir = Path(run_dir)
    log.info("run directory: %s", run_dir.resolve())
    if ignored := ignored_safety_keys(cfg):
        log.info("safety=none: no layer, so these safety keys are ignored: %s",
                 ", ".join(f"{k}={v}" for k, v in ignored.items()))
    checkpoint = None
    if resume:  # refused before anything in run_dir is touched
        checkpoint = load_resumable(run_dir)
        check_resumable(checkpoint["config"], OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
                        checkpoint["iterations_done"], cfg.env.num_envs, run_dir=run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    claim = RunClaim(run_dir, resume=resume)  # refused here, before anything is written, if another run owns it
    try:
        return _train_claimed(cfg, run_dir, checkpoint, start)
    finally:
        claim.release()


def _train_claimed(cfg: DictConfig, run_dir: Path, checkpoint: dict | None, start: float) -> dict:
    """:func:`train`'s work, in a run directory this process holds."""
    run_id = checkpoint.get("run_id") if checkpoint is not None else None
    metrics: dict = {"status": "started", "run_id": run_id or uuid.uuid4().hex,
                     "config": OmegaConf.to_container(cfg, resolve=True), "code": code_version()}
    trainer = None
    timing: dict[str, float] = {}
    # Whether run_dir's results are this command's to write: a resume that fails before the
    # run's state is back leaves the (finished) run's files as they were.
    owned = checkpoint is None
    if checkpoint is not None:
        metrics["resumed_from_iteration"] = checkpoint["iterations_done"]
    else:
        write_metrics(metrics, run_dir)  # status "started" with the config, until the run ends one way or another
    try:
        trainer = Trainer(cfg, run_dir)
        trainer.run_id = metrics["run_id"]
        if checkpoint is not None:
            try:
                trainer.restore(checkpoint)
            except (KeyError, IndexError, RuntimeError, TypeError, ValueError) as error:
                raise CheckpointError(f"{run_dir / CHECKPOINT} could not be restored ({type(error).__name__}: "
                                      f"{error}); it is damaged; it was not resumed from") from None
            owned = True
            write_metrics(metrics, run_dir)
            log.info("resumed %s after iteration %d", run_dir, checkpoint["iterations_done"])
        timing["setup_s"] = time.time() - start  # includes fitting (or waiting for) the constraint model
        train_episodes = trainer.train()
        timing["train_s"] = time.time() - start - timing["setup_s"]
        test = trainer.test()
        timing["test_s"] = time.time() - start - timing["setup_s"] - timing["train_s"]
        metrics.update(summarize(train_episodes, "train"), **test)
        metrics.update({f"train/{k}": v for k, v in trainer.train_rates.rates().items()})
        if trainer.fit_report is not None:
            metrics["constraint_model"] = {"path": str(trainer.model_path), **trainer.fit_report.as_dict()}
        check_updates(trainer.faults, trainer.faults_at_start)
        metrics["status"] = "completed"
    except BaseException as error:  # noqa: BLE001 - recorded, then re-raised
        metrics["status"] = "failed"
        if Terminated.received is not None:  # a SIGTERM, whatever library code turned it into
            error = Terminated.from_received()
        metrics["error"] = "".join(traceback.format_exception_only(type(error), error)).strip()
        if isinstance(error, (SafeTorchRLError, Terminated)):  # a refusal or a stop: the message is the news
            log.error("run failed: %s", metrics["error"])
        else:
            log.error("run failed: %s\n%s", metrics["error"], traceback.format_exc())
        raise
    finally:
        metrics["wall_time_s"] = time.time() - start
        metrics["timing"] = timing
        if trainer is not None:
            trainer.count_projection_faults()  # the test phase's
            metrics["faults"] = dict(trainer.faults)
            metrics["iterations"] = trainer.history
        if owned:
            write_outputs(metrics, run_dir, trainer, cfg)
    for line in summary_lines(metrics, run_dir):
        log.info("%s", line)
    return metrics


def check_updates(faults: dict, at_start: dict) -> None:
    """A run that skipped most of its gradient steps for non-finite losses did not train: it fails
    (its metrics and outputs are written all the same), where it used to say "completed". Counted
    over this process's steps (``at_start``: the counts a resume restored), so that a resumed run
    whose every new step was skipped is not hidden by the steps its first part took."""
    count = lambda key: faults.get(key, 0) - at_start.get(key, 0)  # noqa: E731
    skipped, done = count("nonfinite_updates"), count("updates_done")
    if skipped > done:
        raise TrainingDiverged(f"{skipped} of {skipped + done} gradient steps were skipped for non-finite losses "
                               "(faults.nonfinite_updates): the run did not train; lower the learning rates (algo.*_lr) "
                               "or set algo.max_grad_norm (train.log names the losses)")


def write_outputs(metrics: dict, run_dir: Path, trainer: Trainer | None, cfg: DictConfig) -> None:
    """metrics.json, then the weights and plots, then metrics.json again. A failure to save the
    weights or plots is recorded in metrics.json (``save_errors``; the first write holds a
    ``pending`` entry, so a failed rewrite never leaves a record that says all was saved); a
    failure to write metrics.json itself (a full disk, a read-only directory) logs the metrics and
    raises :class:`RunOutputError`, after the weights have been tried."""
    failure = None
    if trainer is not None:  # until the saves are done: a failed rewrite must not leave a clean record
        metrics["save_errors"] = {"pending": "the weights and plots were being written when metrics.json was last "
                                             "saved; this run's rewrite after them failed"}
    try:
        write_metrics(metrics, run_dir)
    except OSError as error:
        failure = error
        log.error("writing %s failed (%s); the run's metrics: %s", run_dir / "metrics.json", error,
                  json.dumps({k: v for k, v in metrics.items() if k != "iterations"}, default=float))
    if trainer is not None:
        savers = trainer.weight_savers()
        if trainer.history:
            for plot in PLOTS:
                savers[plot] = lambda plot=plot: plot_training(trainer.history, run_dir, run_title(cfg), names=(plot,))
        save_errors = {}
        for name, save in savers.items():
            try:
                save()
            except Exception as error:  # noqa: BLE001 - recorded in metrics.json, the run's numbers stay
                save_errors[name] = "".join(traceback.format_exception_only(type(error), error)).strip()
                log.error("saving %s failed: %s", name, save_errors[name])
        # what evaluate checks a run's weights against: a file copied in from another run differs
        metrics["weights_sha256"] = {name: file_sha256(run_dir / name) for name in ("actor.pt", "critic.pt")
                                     if name not in save_errors and (run_dir / name).is_file()}
        if failed := trainer.faults.get("checkpoint_failures"):  # the run cannot be resumed or extended from its end
            save_errors["checkpoint"] = (f"{failed} checkpoint write(s) failed (faults.checkpoint_failures); "
                                         f"{run_dir / CHECKPOINT} holds the last one written, if any")
        metrics.pop("save_errors")
        if save_errors:
            metrics["save_errors"] = save_errors
        if failure is None:
            try:
                write_metrics(metrics, run_dir)
            except OSError as error:
                failure = error
    if failure is not None:
        raise RunOutputError(f"{run_dir / 'metrics.json'} could not be written ({failure}); the run's metrics "
                             f"are in the log above (and in {run_dir / 'train.log'} if it could be written)") from None


def run_title(cfg: DictConfig) -> str:
    """Who a run is, for its figures: case study, strategy, seed, experiment."""
    from safe_torchrl.report import case_study, method_name

    config = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    method = method_name(config)
    return f"{case_study(config)}, {method}, seed {config['seed']} (experiment={config['experiment']})"


def code_version() -> dict:
    """The git commit of the code that ran (and whether it had uncommitted changes), if known."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": dirty if commit else None}


def write_metrics(metrics: dict, run_dir: Path) -> None:
    """metrics.json, atomically: a reader sees the old file or the new one, and a failed write
    (a full disk) leaves no partial file behind."""
    atomic_write(run_dir / "metrics.json", lambda f: json.dump(metrics, f, indent=2, default=float), binary=False)
