"""Train a multi-agent learner on a VMAS task, behind the safety layer (or without it).

    python train.py                                   # default run (<= 10 min on 2 CPU cores)
    python train.py safety=soft env.init=unsafe seed=3
    python train.py experiment=paper_ed safety=hard
    python train.py -m safety=none,hard,soft seed=0,1,2
    python train.py resume=outputs/<date>/<time>_default_soft_seed0 [episodes=4000]

Exit codes: 0 done; 2 refused (a setting, a checkpoint or a cache file; the message names it);
3 some results could not be written (the message says where the metrics are); 143 stopped by
SIGTERM (recorded as failed, resumable from its last checkpoint). A sweep runs
every job and exits 1 at the end if any failed, listing them (also in <sweep dir>/failed_jobs.txt).
"""
import logging
import os
import signal
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from safe_torchrl.config import register_configs, validate
from safe_torchrl.resume import resume_config

register_configs()


_started = []  # set once the task function runs: an error before it is Hydra's refusal of the command line


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    from safe_torchrl.errors import RunOutputError, SafeTorchRLError, Terminated

    _started.append(True)
    try:
        validate(cfg)  # before any compute
        if cfg.resume:  # the stored run's config, with this command's overrides
            cfg = resume_config(cfg, list(HydraConfig.get().overrides.task))
            validate(cfg)
    except ValueError as error:
        return fail(2, str(error))
    from safe_torchrl.trainer import train

    tag_sweep_job()
    stop_on_sigterm()
    try:
        try:
            metrics = train(cfg, cfg.resume or HydraConfig.get().runtime.output_dir, resume=bool(cfg.resume))
        except BaseException:  # noqa: BLE001 - a SIGTERM, however library code passed it on
            if Terminated.received is None:
                raise
            print(f"error: {Terminated.from_received()}; the run is recorded as failed and can be resumed from its "
                  "last checkpoint", file=sys.stderr)
            sys.exit(128 + signal.SIGTERM)
    except RunOutputError as error:
        return fail(3, str(error))
    except SafeTorchRLError as error:
        return fail(2, str(error))
    except Exception as error:  # noqa: BLE001 - in a sweep: recorded, the other jobs run; alone: as Python does
        if HydraConfig.get().mode != RunMode.MULTIRUN:
            raise
        return fail(1, f"{type(error).__name__}: {error} (the traceback is in the job's train.log)")
    if metrics.get("save_errors"):  # the metrics are written; some weights or plots are not
        return fail(3, f"some outputs could not be saved (save_errors in metrics.json): {metrics['save_errors']}")
    return metrics.get("test/reward_mean", float("nan"))


def fail(code: int, message: str) -> float:
    """A single run exits with ``code``. A sweep job records the failure in the sweep directory
    (``failed_jobs.txt``) and returns, so the other jobs run; the sweep exits non-zero at the end,
    listing them (``safe_torchrl.callbacks.ValidateOnStart.on_multirun_end``)."""
    print(f"error: {message}", file=sys.stderr)
    config = HydraConfig.get()
    if config.mode != RunMode.MULTIRUN:
        sys.exit(code)
    from safe_torchrl.callbacks import record_failed_job

    record_failed_job(config.sweep.dir, config.job.num, config.job.override_dirname or "defaults", code, message)
    return float("nan")


def stop_on_sigterm() -> None:
    """SIGTERM raises :class:`~safe_torchrl.errors.Terminated` in the run, so that it ends as a
    failure it records (metrics.json "failed", its outputs written, its directory's lock released)
    instead of vanishing at "started" with its lock left behind."""
    from safe_torchrl.errors import Terminated

    def terminate(signum, frame):
        Terminated.received = signal.Signals(signum).name
        raise Terminated.from_received()

    try:
        signal.signal(signal.SIGTERM, terminate)
    except ValueError:  # not the main thread (a launcher's worker thread): the default stays
        pass


_record_factory = logging.getLogRecordFactory()


def tag_sweep_job() -> None:
    """In a sweep, start every log line of this job with its number and overrides (joblib's
    workers run several jobs one after another, so the tag is set afresh for each)."""
    config = HydraConfig.get()
    if config.mode != RunMode.MULTIRUN:
        logging.setLogRecordFactory(_record_factory)
        return
    tag = f"[job {config.job.num}: {config.job.override_dirname or 'defaults'}] "

    def factory(*args, **kwargs):
        record = _record_factory(*args, **kwargs)
        record.msg = tag + str(record.msg)
        return record

    logging.setLogRecordFactory(factory)


def run_command_line() -> None:
    """``main()``, with Hydra's refusals of the command line (a value of the wrong type, a group
    option that does not exist, an override it cannot parse) as one line and exit code 2, and a
    failure of Hydra's own writes before the run as one line and exit code 3. With
    HYDRA_FULL_ERROR set by the user, Hydra's own report stays."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from safe_torchrl.callbacks import hydra_refusal

    if os.environ.get("HYDRA_FULL_ERROR"):
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra then raises its errors instead of printing them
    try:
        main()
    except (HydraException, OmegaConfBaseException) as error:
        if _started:
            raise
        print(f"error: {hydra_refusal(error)}", file=sys.stderr)
        sys.exit(2)
    except OSError as error:  # Hydra's own record of the run (.hydra/, under a full disk or a file-size limit)
        if _started:
            raise
        print(f"error: Hydra could not write the run's record ({error}); nothing was run: free disk space or raise "
              "the file-size limit (ulimit -f), then rerun", file=sys.stderr)
        sys.exit(3)


if __name__ == "__main__":
    run_command_line()
