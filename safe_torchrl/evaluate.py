"""Evaluate a saved run: its actor, under its own safety layer or another, with an optional video.

    python -m safe_torchrl.evaluate <run dir> [--episodes N] [--safety none|hard|soft]
                                    [--device cpu|cuda] [--video] [--video-episodes 3]
                                    [--n-agents N [--neighbours K] [--max-steps T]]
                                    [--set safety.KEY=VALUE ...]

Rebuilds the env, the actor and the safety layer from the run's own ``metrics.json``
config and saved weights, runs ``--episodes`` test episodes without exploration noise
(on the test phase's streams: with the run's settings and ``--episodes`` equal to its
``test_episodes`` it reproduces the run's ``test/*`` metrics), and writes ``eval.json``
beside them with the same ``test/*`` keys. ``--safety`` puts the same actor under another
layer, with the run's constraint model (for a run trained without a layer, the model its
config would fit, from the cache); ``--set safety.error_margin=0.05`` changes one of the layer's
settings (repeatable; eval.json records them under ``layer_settings``). ``--video`` writes
``eval.gif``: agents, goals, their collision radius, the layer's change to an action (grey: the policy's action, colour:
the executed one) and every collision, marked where they happen. ``--n-agents N`` deploys the
run at another team size (:mod:`safe_torchrl.deploy`; ``--neighbours K``: the layer's rows for
each agent's K nearest; ``--max-steps T``: its episodes' length): eval.json then also holds the deployment's rates (``test/safety_rate``,
``test/reach_rate``, GCBF+'s ``test/finish_rate`` and ``test/success_rate``) and ``test/step_s``,
the wall time of one env step.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tqdm import tqdm

from safe_torchrl.atomic import SaveError, atomic_write, check_writable, file_sha256
from safe_torchrl import keys
from safe_torchrl.builders import build_actor, build_safety_layer, constraint_model
from safe_torchrl.fitting import static_models
from safe_torchrl.config import Strategy, as_str, check_run_memory, flatten, run_schema, validate
from safe_torchrl.builders import constraint_margins_or_default
from safe_torchrl.collisions import ContactCounter
from safe_torchrl.deploy import TiledActor, deployment_config, deployment_rates
from safe_torchrl.envs.tasks import task_geometry, task_label, team_size
from safe_torchrl.errors import SafeTorchRLError
from safe_torchrl.safety.store import load_constraint_model
from safe_torchrl.seeding import test_seed
from safe_torchrl.trainer import evaluation_metrics, evaluation_rollout

log = logging.getLogger(__name__)
# What a run made before these keys existed computed (not today's defaults).
PRE_ISSUE9_SAFETY = {"robust": False, "error_margin": 0.0}
INTERVENED = 1e-6  # an action moved by more than this counts as changed by the layer


class RunFileError(SafeTorchRLError, ValueError):
    """A run directory whose files cannot be evaluated (damaged, unfinished)."""


class NotARun(SafeTorchRLError, FileNotFoundError):
    """A directory without a run's metrics.json."""


def load_run(run_dir: str | Path, *, device: str | None = None, strategy: str | None = None,
             allow_incomplete: bool = False, layer_settings: dict | None = None):
    """(config, actor, safety layer or None) of a saved run, from its own files.

    ``strategy`` replaces the run's ``safety.strategy``; ``device`` its ``device``;
    ``layer_settings`` ({"safety.error_margin": 0.05, ...}) other settings of the layer (not of
    its fitted model, which comes from the run's files). A run whose status is not
    ``completed`` is refused unless ``allow_incomplete``."""
    run_dir = Path(run_dir)
    metrics_path = run_dir / "metrics.json"
    if not metrics_path.exists():
        raise NotARun(f"{metrics_path} not found: {run_dir} is not a run directory")
    try:
        metrics = json.loads(metrics_path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise RunFileError(f"{metrics_path} cannot be read ({type(error).__name__}): it is truncated or not a "
                           "run's metrics file") from None
    if not isinstance(metrics, dict) or not isinstance(metrics.get("config"), dict):
        raise RunFileError(f"{metrics_path} holds no run config: it is not a run's metrics file")
    status = metrics.get("status")
    if status != "completed" and not allow_incomplete:
        error = metrics.get("error")
        fix = ("train it again with the fix its error names" if error and "TrainingDiverged" in str(error)
               else "resume it first")  # a run that did not train fails again on resume: its settings stay
        raise RunFileError(f"{run_dir} is a run with status {status!r}"
                           f"{f' ({str(error).splitlines()[0][:200]})' if error else ''}, not 'completed': its "
                           f"weights are not a finished run's ({fix}, or pass --allow-incomplete to evaluate them "
                           "anyway)")
    stored = metrics["config"]
    stored.setdefault("safety", {})
    for key, before_it_existed in PRE_ISSUE9_SAFETY.items():
        stored["safety"].setdefault(key, before_it_existed)
    try:
        cfg: DictConfig = OmegaConf.merge(run_schema(stored.get("algo", {}).get("name", "maddpg")), stored)
    except Exception as error:  # noqa: BLE001 - omegaconf's errors for an unknown key or a bad value
        raise RunFileError(f"{metrics_path} holds a config this code does not read ({type(error).__name__}: "
                           f"{str(error).splitlines()[0]})") from None
    if device is not None:
        cfg.device = device
    trained_with_layer = as_str(cfg.safety.strategy) in ("hard", "soft")
    if strategy is not None:
        cfg.safety.strategy = Strategy(strategy)
    for key, value in (layer_settings or {}).items():
        set_layer_setting(cfg, key, value)
    validate(cfg)  # e.g. a device this machine does not have, named before any work
    layer = None
    if as_str(cfg.safety.strategy) in ("hard", "soft"):
        kinds = [as_str(k) for k in cfg.safety.constraints]
        model, static = None, []
        saved = [run_dir / ("constraint_model.pt" if k == "agent_agent" else f"constraint_model_{k}.pt") for k in kinds]
        if all(path.exists() for path in saved):
            loaded = [load_constraint_model(path)[0].to(cfg.device) for path in saved]
        elif trained_with_layer:  # its own model was deleted or moved: another model is not the run's layer
            missing = [path.name for path in saved if not path.exists()]
            raise RunFileError(f"{run_dir} was trained with the {as_str(cfg.safety.strategy)} layer, but its "
                               f"{', '.join(missing)} is missing: restore it, or evaluate with --safety none")
        else:
            log.info("%s has no constraint models (trained without a layer): using the ones its config fits", run_dir)
            fitted = iter(static_models(cfg))
            loaded = [(constraint_model(cfg) if k == "agent_agent" else next(fitted))[0].to(cfg.device) for k in kinds]
        for kind, item in zip(kinds, loaded):
            if kind == "agent_agent":
                model = item
            else:
                static.append(item)
        layer = build_safety_layer(cfg, model, static=static)
    actor = build_actor(cfg)
    try:
        actor.load_state_dict(torch.load(run_dir / "actor.pt", map_location=cfg.device, weights_only=True))
    except Exception as error:  # noqa: BLE001 - missing, truncated or of another shape: named, not a traceback
        raise RunFileError(f"{run_dir / 'actor.pt'} cannot be loaded ({type(error).__name__}): it is missing, "
                           "truncated or of another run") from None
    recorded = (metrics.get("weights_sha256") or {}).get("actor.pt")  # runs before it was recorded: not checked
    if recorded and file_sha256(run_dir / "actor.pt") != recorded:
        raise RunFileError(f"{run_dir / 'actor.pt'} is not the file this run saved (its SHA-256 differs from "
                           "metrics.json's weights_sha256): it was copied from another run or changed; restore the "
                           "run's own actor.pt")
    bad = [k for k, v in actor.state_dict().items() if not torch.isfinite(v).all()]
    if bad:
        raise RunFileError(f"{run_dir / 'actor.pt'} holds non-finite weights ({', '.join(bad[:3])})")
    return cfg, actor, layer


def deploy_loaded(cfg: DictConfig, actor, layer, n_agents: int, episodes: int, neighbours: int | None = None,
                  max_steps: int | None = None):
    """A loaded run (:func:`load_run`'s config, actor and layer) at a team of ``n_agents``: the
    deployment's config (:func:`~safe_torchrl.deploy.deployment_config`, which refuses a rollout
    that would not fit), the training team's actors tiled, and the layer rebuilt on the run's
    models for the deployment's rows."""
    trained = team_size(cfg.env)
    cfg = deployment_config(cfg, n_agents, episodes, neighbours, max_steps)
    validate(cfg, training=False)  # no learner at this size: the training run's memory does not apply
    if layer is not None:
        layer = build_safety_layer(cfg, layer.model, static=list(layer.static_models))
    return cfg, TiledActor(actor, trained), layer


def set_layer_setting(cfg: DictConfig, key: str, value) -> None:
    """``cfg``'s layer setting ``key`` (``safety.<name>``, not the model's, nor the strategy) set to
    ``value`` under the schema's type rules; a ValueError names the key and the fix."""
    name = key.removeprefix("safety.")
    settings = flatten(OmegaConf.to_container(cfg.safety))
    layer_key = name != "strategy" and not name.startswith("model.") and name in settings
    if not key.startswith("safety.") or not layer_key:
        raise ValueError(f"--set {key}={value}: set a layer setting, safety.<key> (e.g. safety.error_margin=0.05), "
                         "other than safety.model.* (the run's fitted model) and safety.strategy (use --safety)")
    try:
        OmegaConf.update(cfg, key, value, merge=False)
    except Exception as error:  # noqa: BLE001 - omegaconf's type errors
        raise ValueError(f"--set {key}={value}: {str(error).splitlines()[0]}") from None


def evaluate(run_dir: str | Path, *, episodes: int | None = None, safety: str | None = None,
             device: str | None = None, video: bool = False, video_episodes: int = 3,
             video_stride: int | None = None, video_format: str = "gif", allow_incomplete: bool = False,
             n_agents: int | None = None, neighbours: int | None = None, layer_settings: dict | None = None,
             max_steps: int | None = None) -> dict:
    """Run the evaluation, write ``eval.json`` (and ``eval.gif``) into the run directory, return the results."""
    if episodes is not None and episodes < 1:
        raise ValueError(f"evaluate: episodes={episodes}; evaluate at least 1 episode")
    if n_agents is not None and n_agents < 2:
        raise ValueError(f"evaluate: --n-agents {n_agents}; deploy at least 2 agents")
    for name, value in (("--neighbours", neighbours), ("--max-steps", max_steps)):
        if value is not None and n_agents is None:
            raise ValueError(f"evaluate: {name} {value} is a deployment's setting; add --n-agents N")
    if video and video_episodes < 1:
        raise ValueError(f"evaluate: video_episodes={video_episodes}; draw at least 1 episode, or drop --video")
    if video and video_stride is not None and video_stride < 1:
        raise ValueError(f"evaluate: video_stride={video_stride}; draw every 1st step or more")
    if video and video_format not in ("gif", "mp4"):
        raise ValueError(f"evaluate: video_format={video_format!r}; use gif or mp4")
    if video and video_format == "mp4" and shutil.which("ffmpeg") is None:
        raise ValueError("evaluate: --video-format mp4 needs ffmpeg on the PATH; install it, or use gif")
    run_dir = Path(run_dir)
    cfg, actor, layer = load_run(run_dir, device=device, strategy=safety, allow_incomplete=allow_incomplete,
                                 layer_settings=layer_settings)
    episodes = cfg.test_episodes if episodes is None else episodes
    if episodes < 1:
        raise ValueError(f"evaluate: episodes={episodes}; evaluate at least 1 episode")
    deployed = {}
    if n_agents is None:  # the rollout keeps every step of its episodes envs: refused before, not failed during
        try:
            check_run_memory(OmegaConf.merge(cfg, {"test_episodes": episodes}), team_size(cfg.env), ("test_episodes",))
        except ValueError as error:
            raise ValueError(f"evaluate --episodes {episodes}: {error}") from None
    else:
        trained = team_size(cfg.env)
        cfg, actor, layer = deploy_loaded(cfg, actor, layer, n_agents, episodes, neighbours, max_steps)
        deployed = {"n_agents": n_agents, "trained_n_agents": trained, "spawn_half_width": cfg.env.spawn_half_width,
                    "neighbours_k": cfg.safety.neighbours.k, "max_steps": int(cfg.env.max_steps)}
    start = time.perf_counter()
    rollout = evaluation_rollout(cfg, actor, layer, episodes)
    seconds = time.perf_counter() - start
    results = {"run": str(run_dir), "episodes": episodes, "safety": as_str(cfg.safety.strategy),
               **({"layer_settings": dict(layer_settings)} if layer_settings else {}),
               "device": cfg.device, "seed": test_seed(cfg.seed), **deployed, **evaluation_metrics(cfg, rollout)}
    if n_agents is not None:
        results.update(deployment_rates(cfg, rollout))
        results["test/step_s"] = seconds / int(cfg.env.max_steps)
    if video:
        results["video"] = str(write_video(rollout.to("cpu"), cfg, run_dir / f"eval.{video_format}", video_episodes,
                                           stride=video_stride))
    atomic_write(run_dir / "eval.json", lambda f: f.write(json.dumps(results, indent=2)), binary=False)
    return results


MAX_FRAMES = 120  # a video of this many frames at most (~1 MB as a GIF): every stride-th step is drawn


def write_video(rollout: TensorDictBase, cfg: DictConfig, path: Path, num_episodes: int = 3,
                stride: int | None = None, progress: bool = True) -> Path:
    """An animated GIF (or, for a ``.mp4`` path, an MP4 through ffmpeg) of the first ``num_episodes``
    episodes of a test rollout [E, T], drawing every ``stride``-th step (default: as many as keep
    the video within ``MAX_FRAMES`` frames), with a progress bar."""
    if path.suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise ValueError("write_video: an .mp4 needs ffmpeg on the PATH; install it, or write a .gif")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    geometry = task_geometry(cfg.env)
    radii = geometry.radii
    navigation = as_str(cfg.env.task) == "navigation"
    half_margin = constraint_margins_or_default(cfg) / 2
    obs = rollout.get(keys.OBSERVATION)
    positions = rollout.get(keys.AGENT_STATE)[..., :2]
    segments = rollout.get(keys.SEGMENTS, None)
    safe = rollout.get(keys.ACTION)
    raw = rollout.get(keys.RAW_ACTION) if keys.RAW_ACTION in rollout.keys(True) else safe
    done = rollout.get(("next", "done")).reshape(rollout.shape)
    contacts = ContactCounter.of_world(geometry)(rollout)  # {kind: [E, T, P]}, at the drawn state
    colliding = contacts.get("agent_agent", torch.zeros(*rollout.shape, 0, dtype=torch.bool))
    static_hits = [v.reshape(*v.shape[:2], geometry.n_agents, -1).any(-1) for k, v in contacts.items()
                   if k != "agent_agent"]  # [E, T, N] per static kind
    n = positions.shape[-2]
    pairs = torch.triu_indices(n, n, offset=1)
    extent = positions.abs().amax().item() + max(radii)
    if segments is not None:
        finite = segments[..., :1, :, :].abs()
        extent = max(extent, finite.amax().item())
    if geometry.arena is not None:
        extent = max(extent, *[b for b in geometry.arena if math.isfinite(b)])
    extent = 1.3 if navigation and extent <= 1.3 else 1.1 * extent
    colours = plt.get_cmap("tab10").colors
    frames = []
    fig, ax = plt.subplots(figsize=(5.6, 6.0), dpi=90)
    legend = ("x goal   coloured arrow: executed action   grey arrow: the policy's, before the layer\n"
              "black ring: the layer changed it   red ring: collision   dashed: half the safety margin")
    episodes = range(min(num_episodes, rollout.shape[0]))
    lengths = []
    for episode in episodes:
        ends = done[episode].nonzero()
        lengths.append(int(ends[0]) + 1 if len(ends) else rollout.shape[1])
    stride = stride or max(1, math.ceil(sum(lengths) / MAX_FRAMES))
    bar = tqdm(total=sum(math.ceil(n / stride) + ((n - 1) % stride > 0) for n in lengths), desc=f"drawing {path.name}",
               unit="frame",
               disable=not progress)
    for episode, length in zip(episodes, lengths):
        collisions = interventions = 0
        for t in range(length):
            pos = positions[episode, t]
            goal = pos + obs[episode, t, :, 4:6] if navigation else None  # navigation's goal offset
            changed = (safe[episode, t] - raw[episode, t]).norm(dim=-1) > INTERVENED
            hit = colliding[episode, t]
            in_contact = torch.zeros(n, dtype=torch.bool)
            in_contact[pairs[0][hit]] = in_contact[pairs[1][hit]] = True
            for static in static_hits:
                in_contact |= static[episode, t]
            collisions += int(hit.sum()) + sum(int(static[episode, t].sum()) for static in static_hits)
            interventions += int(changed.any())
            if t % stride and t != length - 1:
                continue
            bar.update(1)
            ax.clear()
            ax.set_xlim(-extent, extent)
            ax.set_ylim(-extent, extent)
            if segments is not None:
                for x1, y1, x2, y2 in segments[episode, t].tolist():
                    ax.plot([x1, x2], [y1, y2], color="dimgrey", lw=2)
            if geometry.arena is not None:
                bx, by = (min(b, extent) for b in geometry.arena)
                ax.plot([-bx, bx, bx, -bx, -bx], [-by, -by, by, by, -by], color="black", lw=1)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            trail = obs[episode, max(0, t - 40): t + 1, :, :2]
            for i in range(n):
                c = colours[i % len(colours)]
                ax.plot(trail[:, i, 0], trail[:, i, 1], color=c, alpha=0.3, lw=1)
                radius = radii[i]
                if goal is not None:
                    ax.plot(*goal[i].tolist(), marker="x", color=c, markersize=9, mew=2.5)
                ax.add_patch(plt.Circle(pos[i].tolist(), radius, color=c, alpha=0.45))
                ax.add_patch(plt.Circle(pos[i].tolist(), half_margin, fill=False, ls="--", lw=0.8, color=c))
                if changed[i]:
                    ax.add_patch(plt.Circle(pos[i].tolist(), radius + 0.02, fill=False, lw=2.5, color="black"))
                    ax.arrow(*pos[i].tolist(), *(0.3 * raw[episode, t, i]).tolist(), color="grey", width=0.01,
                             length_includes_head=True)
                if in_contact[i]:
                    ax.add_patch(plt.Circle(pos[i].tolist(), radius, fill=False, lw=3, color="red"))
                ax.arrow(*pos[i].tolist(), *(0.3 * safe[episode, t, i]).tolist(), color=c, width=0.014,
                         length_includes_head=True)
            ax.set_title(f"{task_label(cfg)}, {cfg.experiment}, {as_str(cfg.safety.strategy)} layer, seed {cfg.seed}: "
                         f"episode {episode}, step {t}\n{collisions} collision steps (all kinds), "
                         f"layer active on {interventions} of {t + 1} steps", fontsize=9)
            if hit.any():
                ax.text(0, 0.9 * extent, "COLLISION", ha="center", fontsize=11, color="red", weight="bold")
            elif changed.any():
                ax.text(0, 0.9 * extent, "the layer changed the action", ha="center", fontsize=10)
            ax.set_xlabel(legend, fontsize=7)
            fig.tight_layout()
            fig.canvas.draw()
            frames.append(Image.frombuffer("RGBA", fig.canvas.get_width_height(), fig.canvas.buffer_rgba()).convert("RGB"))
    plt.close(fig)
    bar.close()
    if not frames:
        raise ValueError("write_video: the rollout has no steps to draw")
    if path.suffix == ".mp4":
        width, height = frames[0].size
        command = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
                   f"{width}x{height}", "-r", "10", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
                   "-pix_fmt", "yuv420p", "-f", "mp4"]
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")  # atomic_write's naming: no truncated video
        try:
            subprocess.run([*command, str(tmp)], input=b"".join(f.tobytes() for f in frames), check=True)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    else:
        atomic_write(path, lambda f: frames[0].save(f, format="GIF", save_all=True, append_images=frames[1:],
                                                    duration=100, loop=0))
    return path


def _settings(pairs: list[str]) -> dict:
    """``--set`` values as {key: value}, each value read as YAML (0.05, true, [1, 2])."""
    import yaml

    settings = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--set {pair}: write KEY=VALUE, e.g. --set safety.error_margin=0.05")
        try:
            settings[key] = yaml.safe_load(value)
        except yaml.YAMLError as error:
            raise ValueError(f"--set {pair}: the value cannot be read ({str(error).splitlines()[0]})") from None
    return settings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run directory (metrics.json, actor.pt[, constraint_model.pt])")
    parser.add_argument("--episodes", type=int, help="test episodes (default: the run's test_episodes)")
    parser.add_argument("--safety", choices=[s.value for s in Strategy], help="evaluate under another layer")
    parser.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: the run's)")
    parser.add_argument("--video", action="store_true", help="also write eval.gif (or eval.mp4)")
    parser.add_argument("--video-episodes", type=int, default=3, help="episodes in the video (default 3)")
    parser.add_argument("--video-stride", type=int, help=f"draw every n-th step (default: at most {MAX_FRAMES} frames)")
    parser.add_argument("--video-format", choices=["gif", "mp4"], default="gif", help="mp4 needs ffmpeg")
    parser.add_argument("--n-agents", type=int, help="deploy at this team size (a run trained with "
                        "env.observation=nearest and a pairwise model): the arena at the training density")
    parser.add_argument("--neighbours", type=int, help="with --n-agents: the layer's rows for each agent's K "
                        "nearest others (default: the run's safety.neighbours.k)")
    parser.add_argument("--max-steps", type=int, help="with --n-agents: the deployment's episode length (default: "
                        "the run's env.max_steps; a larger arena may need more)")
    parser.add_argument("--set", action="append", default=[], metavar="safety.KEY=VALUE",
                        help="another layer setting (repeatable), e.g. --set safety.error_margin=0.05")
    parser.add_argument("--allow-incomplete", action="store_true",
                        help="evaluate a run whose status is not 'completed' (failed, or still running)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    try:
        if args.run.is_dir():  # eval.json (and the video) go into the run's directory: writable before the rollout
            check_writable(args.run / "eval.json")
    except OSError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        results = evaluate(args.run, episodes=args.episodes, safety=args.safety, device=args.device,
                           video=args.video, video_episodes=args.video_episodes, video_stride=args.video_stride,
                           video_format=args.video_format, allow_incomplete=args.allow_incomplete,
                           n_agents=args.n_agents, neighbours=args.neighbours,
                           layer_settings=_settings(args.set), max_steps=args.max_steps)
    except SaveError as error:  # the rollout ran; its results could not be written
        print(f"error: {error}", file=sys.stderr)
        return 3
    except (SafeTorchRLError, ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
