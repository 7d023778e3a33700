"""The Hydra callback that checks every run and every sweep point before anything runs
(``hydra.callbacks.validate`` in conf/config.yaml)."""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from safe_torchrl.config import validate
from safe_torchrl.resume import resume_config


class ValidateOnStart(Callback):
    """Hydra callback (``hydra.callbacks`` in conf/config.yaml): validate before anything runs.

    A single run is checked before Hydra creates its run directory, so a refused run leaves
    none, and a refused resume leaves the run's directory as it was. A sweep composes and
    checks *every* point before the first job is launched (locally or on a cluster launcher),
    and names each bad point. A job that fails while running is recorded
    (:func:`record_failed_job`) and the others run; the sweep then exits 1 listing them.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            check_paths(config, "hydra.run.dir")
            validate(config)
            if config.resume:  # the checkpoint and the overrides, before Hydra writes into the run's directory
                validate(resume_config(config, list(config.hydra.overrides.task)))
            else:
                claim_run_dir(config)
        except (ValueError, OSError) as error:  # Hydra would turn any other exception into a warning
            _refuse(str(error))

    def on_multirun_start(self, config: DictConfig, config_name: str | None = None, **kwargs: Any) -> None:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.global_hydra import GlobalHydra
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from hydra.types import RunMode

        try:
            check_paths(config, "hydra.sweep.dir")
        except ValueError as error:
            _refuse(str(error))
        hydra = GlobalHydra.instance().hydra
        arguments = [f"{k}={v}" for k, v in (OmegaConf.select(config, "hydra.sweeper.params") or {}).items()]
        arguments += list(config.hydra.overrides.task)
        overrides = OverridesParser.create(config_loader=hydra.config_loader).parse_overrides(arguments)
        errors = []
        for batch in BasicSweeper.split_arguments(overrides, None):
            for point in batch:
                try:
                    job = hydra.compose_config(config_name, point, run_mode=RunMode.RUN)
                    validate(job)
                    if job.resume:  # a sweep of resumes: every checkpoint before the first job
                        validate(resume_config(job, list(point)))
                except ValueError as error:
                    errors.append(f"  point {' '.join(point)}: {error}")
        if errors:
            _refuse(f"{len(errors)} sweep point(s) refused, no job started:\n" + "\n".join(errors))

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        path = Path(str(config.hydra.sweep.dir)) / FAILED_JOBS
        if path.is_file():
            lines = path.read_text().splitlines()
            _refuse(f"{len(lines)} sweep job(s) failed (the others ran; {path}):\n" + "\n".join(lines), code=1)


GROUPS = ("env", "algo", "safety", "experiment")  # our config groups, whose options are files under conf/<group>/


def check_paths(config: DictConfig, output_key: str) -> None:
    """Refuse group options that reach outside conf/ (``experiment=../../x``) and an empty output
    directory (``hydra.run.dir=''`` writes the run into the working directory)."""
    for group in GROUPS:
        choice = OmegaConf.select(config, f"hydra.runtime.choices.{group}")
        if choice is not None and ("/" in choice or "\\" in choice or choice.startswith(".")):
            raise ValueError(f"{group}={choice}: an option of the {group} group is a file name in conf/{group}/ "
                             f"(no '/', no leading '.'); put your preset in conf/{group}/, or add its directory to "
                             "hydra.searchpath")
    parent, _, leaf = output_key.rpartition(".")
    # unresolved: Hydra resolves the directory's name later (it reads the runtime choices)
    output = OmegaConf.to_container(OmegaConf.select(config, parent), resolve=False).get(leaf)
    if output is None or not str(output).strip():
        raise ValueError(f"{output_key}={output!r}: an empty output directory would put the run's files in the "
                         f"working directory; give {output_key} a directory, or leave it at its default")


def claim_run_dir(config: DictConfig) -> None:
    """Before Hydra writes its files into the run directory: the default name is created
    atomically, numbered if taken (:func:`~safe_torchrl.rundir.unique_run_dir`), and fixed in
    ``config``; a directory the command names must not hold a run already."""
    from hydra.core.hydra_config import HydraConfig

    from safe_torchrl.atomic import check_writable
    from safe_torchrl.rundir import RunDirError, held_run, unique_run_dir

    HydraConfig.instance().set_config(config)  # the directory's name reads hydra's runtime choices
    named = any(o.split("=", 1)[0].lstrip("+~") == "hydra.run.dir" for o in config.hydra.overrides.hydra)
    run_dir = Path(str(config.hydra.run.dir))
    if named:
        check_writable(run_dir, directory=True)
        if run_dir.is_dir() and (found := held_run(run_dir)):
            raise RunDirError(f"hydra.run.dir={run_dir} already holds a run ({found}); choose another directory, "
                              f"or continue that run with resume={run_dir}")
        return
    with read_write(config.hydra), open_dict(config.hydra):
        config.hydra.run.dir = str(unique_run_dir(run_dir))


FAILED_JOBS = "failed_jobs.txt"


def record_failed_job(sweep_dir: str, num: int, overrides: str, code: int, message: str) -> None:
    """One line per failed job in ``sweep_dir/failed_jobs.txt`` (one ``O_APPEND`` write: the
    parallel jobs of a launcher do not interleave)."""
    line = f"  job {num} ({overrides}): exit {code}: {' '.join(message.split())}\n"
    Path(sweep_dir).mkdir(parents=True, exist_ok=True)
    fd = os.open(Path(sweep_dir) / FAILED_JOBS, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def _refuse(message: str, code: int = 2) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(code)
