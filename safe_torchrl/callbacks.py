"""The Hydra callback that checks every run and every sweep point before anything runs
(``hydra.callbacks.validate`` in conf/config.yaml)."""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any

from hydra.errors import HydraException
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict, read_write
from omegaconf.errors import OmegaConfBaseException

from safe_torchrl.config import as_str, validate
from safe_torchrl.resume import resume_config


class ValidateOnStart(Callback):
    """Hydra callback (``hydra.callbacks`` in conf/config.yaml): validate before anything runs.

    A single run is checked before Hydra creates its run directory, so a refused run leaves
    none, and a refused resume leaves the run's directory as it was. A sweep composes and
    checks *every* point before the first job is launched (locally or on a cluster launcher),
    and names each bad point; then its directory is claimed (:func:`claim_sweep_dir`). A job that
    fails while running is recorded (:func:`record_failed_job`) and the others run; the sweep
    then exits 1 listing them.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            check_paths(config, "hydra.run.dir")
            validate(config)
            check_cache_dir(config)
            if config.resume:  # the checkpoint and the overrides, before Hydra writes into the run's directory
                named = [o.partition("=")[2] for o in config.hydra.overrides.hydra if o.startswith("hydra.run.dir=")]
                if named and Path(named[-1]).resolve() != Path(str(config.resume)).resolve():
                    raise ValueError(f"resume={config.resume} with hydra.run.dir={named[-1]}: a resumed run continues "
                                     "in its own directory (its log and Hydra's record would go elsewhere); drop "
                                     "hydra.run.dir")
                validate(resume_config(config, list(config.hydra.overrides.task)))
                hold(Path(str(config.resume)), resume=True)
            else:
                claim_run_dir(config)
        except ValueError as error:  # Hydra would turn any other exception into a warning
            _refuse(str(error))
        except OSError as error:  # creating or locking the run's directory
            key = "resume" if config.resume else "hydra.run.dir"
            _refuse(f"{key}: the run's directory cannot be created or written ({error.strerror or error}: "
                    f"{error.filename or ''}); give {key} a directory this user can create and write")

    def on_multirun_start(self, config: DictConfig, config_name: str | None = None, **kwargs: Any) -> None:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.global_hydra import GlobalHydra
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from hydra.types import RunMode

        try:
            check_paths(config, "hydra.sweep.dir")
        except ValueError as error:
            _refuse(str(error))
        named_dir = _named_sweep_dir(config)
        job_dirs: dict[str, str] = {}  # a job's subdirectory -> the point that has it
        resumes: dict[str, str] = {}  # a resumed run's directory -> the point that resumes it
        hydra = GlobalHydra.instance().hydra
        arguments = [f"{k}={v}" for k, v in (OmegaConf.select(config, "hydra.sweeper.params") or {}).items()]
        arguments += list(config.hydra.overrides.task)
        overrides = OverridesParser.create(config_loader=hydra.config_loader).parse_overrides(arguments)
        errors = []
        points = [point for batch in BasicSweeper.split_arguments(overrides, None) for point in batch]
        for num, point in enumerate(points):  # the basic sweeper numbers its jobs in this order
            try:
                # as the launcher composes a job: the command's Hydra overrides, then the point
                job = hydra.compose_config(config_name, list(config.hydra.overrides.hydra) + list(point),
                                           run_mode=RunMode.RUN)
                validate(job)
                check_cache_dir(job)
                if job.resume:  # a sweep of resumes: every checkpoint before the first job
                    validate(resume_config(job, list(point)))
                    resumed = str(Path(str(job.resume)).resolve())
                    if resumed in resumes:
                        raise ValueError(f"resume={job.resume} is resumed by point {resumes[resumed]} too: two jobs "
                                         "would continue one run; resume each run directory in one point only")
                    resumes[resumed] = " ".join(point)
                else:
                    check_job_dir(job, named_dir, num, job_dirs, " ".join(point))
            except ValueError as error:
                errors.append(f"  point {' '.join(point)}: {error}")
            except (HydraException, OmegaConfBaseException) as error:  # a value of the wrong type, a missing option
                errors.append(f"  point {' '.join(point)}: {hydra_refusal(error)}")
        if errors:
            _refuse(f"{len(errors)} sweep point(s) refused, no job started:\n" + "\n".join(errors))
        try:
            claim_sweep_dir(config)
        except (ValueError, OSError) as error:
            _refuse(str(error))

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
    for key in ("hydra.output_subdir", "hydra.job.name"):  # where Hydra writes its record and the log
        value = OmegaConf.select(config, key)
        if value is not None and (Path(str(value)).is_absolute() or ".." in Path(str(value)).parts
                                  or (key == "hydra.job.name" and "/" in str(value))):
            raise ValueError(f"{key}={value!r} would write outside the run's directory; use a plain name "
                             "(no '/', no '..'), or leave it at its default")
    parent, _, leaf = output_key.rpartition(".")
    # unresolved: Hydra resolves the directory's name later (it reads the runtime choices)
    output = OmegaConf.to_container(OmegaConf.select(config, parent), resolve=False).get(leaf)
    if output is None or not str(output).strip():
        raise ValueError(f"{output_key}={output!r}: an empty output directory would put the run's files in the "
                         f"working directory; give {output_key} a directory, or leave it at its default")


def check_cache_dir(config: DictConfig) -> None:
    """A run with a layer must be able to use its model cache: refused here, not after the run's
    directory is written (a cache path under a regular file, say)."""
    from safe_torchrl.atomic import check_writable

    if as_str(OmegaConf.select(config, "safety.strategy")) in ("none", "lagrangian"):
        return
    cache = Path(str(config.safety.model.cache_dir)).expanduser()
    try:
        check_writable(cache, directory=True)
    except OSError as error:
        raise ValueError(f"safety.model.cache_dir={str(config.safety.model.cache_dir)!r}: {error}; set it (or "
                         "SAFE_TORCHRL_CACHE) to a directory this user can write") from None


def claim_run_dir(config: DictConfig) -> None:
    """Before Hydra writes its files into the run directory: the default name is created
    atomically, numbered if taken (:func:`~safe_torchrl.rundir.unique_run_dir`), and fixed in
    ``config``; a directory the command names must not hold a run already."""
    from hydra.core.hydra_config import HydraConfig

    from safe_torchrl.atomic import check_writable
    from safe_torchrl.rundir import RunDirError, held_run, unique_run_dir

    HydraConfig.instance().set_config(config)  # the directory's name reads hydra's runtime choices
    run_dir = Path(str(config.hydra.run.dir))
    if _named(config, "hydra.run.dir"):
        check_writable(run_dir, directory=True)
        if run_dir.is_dir() and (found := held_run(run_dir)):
            if not (run_dir / "checkpoint.pt").exists():  # it stopped before its first checkpoint: nothing to resume
                raise RunDirError(f"hydra.run.dir={run_dir} already holds a run ({found}) that wrote no checkpoint, "
                                  f"so it cannot be resumed either; choose another directory, or delete {run_dir}")
            raise RunDirError(f"hydra.run.dir={run_dir} already holds a run ({found}); choose another directory, "
                              f"or continue that run with resume={run_dir}")
        if run_dir.is_dir() and (other := sorted(p.name for p in run_dir.iterdir() if not _hydras_own(p.name))):
            raise RunDirError(f"hydra.run.dir={run_dir} holds other files ({', '.join(other[:3])}"
                              f"{', ...' if len(other) > 3 else ''}): it is not a run's directory, and a run would "
                              "write its files among them; name a new or empty directory")
        hold(run_dir, resume=False)  # a second command naming it now is refused before Hydra writes there
        return
    with read_write(config.hydra), open_dict(config.hydra):
        config.hydra.run.dir = str(unique_run_dir(run_dir))


def _hydras_own(name: str) -> bool:
    """What a run that stopped before its first result leaves: Hydra's record and log, our lock."""
    return name in (".hydra", "run.lock") or name.endswith(".log")


def claim_sweep_dir(config: DictConfig) -> Path:
    """The sweep's directory, claimed before any job writes. The default name (a time stamp) is
    created atomically and numbered if taken, as a run's is: two sweeps started in the same second
    used to share it. Hydra recomposes every job's config from ``hydra.overrides.hydra``, so the
    claimed name is pinned there as an override, where every job (on any launcher) reads it."""
    from hydra.core.hydra_config import HydraConfig

    from safe_torchrl.atomic import check_writable
    from safe_torchrl.rundir import unique_run_dir

    if (sweep_dir := _named_sweep_dir(config)) is not None:
        check_writable(sweep_dir, directory=True)
        return sweep_dir
    HydraConfig.instance().set_config(config)
    sweep_dir = unique_run_dir(Path(str(config.hydra.sweep.dir)))
    with read_write(config.hydra), open_dict(config.hydra):
        config.hydra.sweep.dir = str(sweep_dir)
        config.hydra.overrides.hydra.append(f"hydra.sweep.dir={_override_value(str(sweep_dir))}")
    return sweep_dir


def hold(run_dir: Path, *, resume: bool) -> None:
    """Take ``run_dir``'s :class:`~safe_torchrl.rundir.RunClaim` before Hydra writes its record
    and log there; this process's ``train()`` holds it on, and it is released at exit if the run
    never starts."""
    import atexit

    from safe_torchrl.rundir import RunClaim

    run_dir.mkdir(parents=True, exist_ok=True)
    atexit.register(RunClaim(run_dir, resume=resume).release)


def check_job_dir(job: DictConfig, sweep_dir: Path | None, num: int, taken: dict[str, str], point: str) -> None:
    """Refuse a sweep point whose job directory leaves the sweep's (``hydra.sweep.subdir`` absolute
    or with ``..``), is another point's (a subdir without ``${hydra.job.num}``), or already holds a
    run (a named ``hydra.sweep.dir`` of an earlier sweep; ``sweep_dir`` None: a new default one).
    Hydra would write the job's ``.hydra/`` record there before the run's own checks."""
    from hydra.core.hydra_config import HydraConfig

    from safe_torchrl.rundir import RunDirError, held_run

    with read_write(job.hydra), open_dict(job.hydra):
        job.hydra.job.num = num
    HydraConfig.instance().set_config(job)
    subdir = str(job.hydra.sweep.subdir)
    if not subdir.strip() or Path(subdir).is_absolute() or ".." in Path(subdir).parts:
        raise RunDirError(f"hydra.sweep.subdir={subdir!r}: a job's directory must be a relative path inside the "
                          "sweep directory (not empty, not absolute, no '..'); leave it at its default")
    if (other := taken.setdefault(subdir, point)) != point:
        raise RunDirError(f"hydra.sweep.subdir={subdir!r} is also the directory of point {other}; every job needs "
                          "its own (keep ${hydra.job.num} in hydra.sweep.subdir)")
    job_dir = None if sweep_dir is None else sweep_dir / subdir
    if job_dir is not None and job_dir.is_dir() and (found := held_run(job_dir)):
        raise RunDirError(f"its job directory {job_dir} already holds a run ({found}); choose another "
                          "hydra.sweep.dir, or leave it at its default (a new directory per sweep)")


def _named_sweep_dir(config: DictConfig) -> Path | None:
    """The sweep directory the command line names, else None (the default: a time stamp)."""
    from hydra.core.hydra_config import HydraConfig

    if not _named(config, "hydra.sweep.dir"):
        return None
    HydraConfig.instance().set_config(config)
    return Path(str(config.hydra.sweep.dir))


def _named(config: DictConfig, key: str) -> bool:
    """Whether the command line sets the Hydra key ``key``."""
    return any(o.split("=", 1)[0].lstrip("+~") == key for o in config.hydra.overrides.hydra)


def _override_value(value: str) -> str:
    """``value`` as Hydra's override grammar reads it back unchanged."""
    if re.fullmatch(r"[\w./-]+", value):
        return value
    value = re.sub(r"(\\+)(?='|$)", lambda run: run.group(1) * 2, value)  # only these backslashes escape
    return "'" + value.replace("'", "\\'") + "'"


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


def hydra_refusal(error: BaseException) -> str:
    """Hydra's refusal of a command line (an override it cannot parse, a value of the wrong type, a
    group option that does not exist) as one line that names the override and the fix: Hydra's own
    message runs over several lines (the schema's class names, its search path, a stack-trace hint)."""
    lines = [line.strip() for e in (error, error.__cause__) if e is not None for line in str(e).splitlines()]
    lines = [line for line in lines if line]
    merging = next((line.removeprefix("Error merging override ") for line in lines
                    if line.startswith("Error merging override ")), None)
    if merging is not None:  # a value the schema's type refuses: its first line says why
        reason = next((line for line in lines[1:] if not re.match(r"(full_key|reference_type|object_type)[:=]", line)),
                      "the schema refuses it")
        return (f"config: {merging} is invalid: {reason} (`python train.py --cfg job` prints every key with its "
                "value)")
    missing = re.search(r"Could not find '([^']+)'", str(error))
    if missing is not None:  # a group option that does not exist
        group, _, option = missing.group(1).rpartition("/")
        text = str(error)
        start = text.find("Available options")
        options = [o for o in re.findall(r"^\t(\S+)$", text[start:], flags=re.M) if not o.endswith("_schema")] \
            if start >= 0 else []  # (an algorithm's *_schema is its structured config, not an option)
        choose = f"choose one of {', '.join(options)}" if options else "`python train.py --help` lists the groups"
        return f"config: {group}={option} is invalid: the {group} group has no option {option!r}; {choose}"
    reason = "; ".join(line for line in lines if not line.startswith(("Set the environment", "See https://")))
    return (f"config: the command line could not be read: {reason} (quote a value holding brackets, commas or "
            "spaces, e.g. 'algo.actor_hidden=[64,64]'; see Hydra's override grammar)")
