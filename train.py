"""Train Safe MADDPG on VMAS navigation.

    python train.py                                   # default run (<= 10 min on 2 CPU cores)
    python train.py safety=soft env.init=unsafe seed=3
    python train.py experiment=paper_ed safety=hard
    python train.py -m safety=none,hard,soft seed=0,1,2
    python train.py resume=outputs/<date>/<time>_default_soft_seed0 [episodes=4000]

Exit codes: 0 done; 2 refused (a setting, a checkpoint or a cache file; the message names it);
3 the results could not be written (the message says where the metrics are).
"""
import logging
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from safe_torchrl.config import register_configs, validate
from safe_torchrl.resume import resume_config

register_configs()


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    from safe_torchrl.errors import RunOutputError, SafeTorchRLError

    try:
        validate(cfg)  # before any compute
        if cfg.resume:  # the stored run's config, with this command's overrides
            cfg = resume_config(cfg, list(HydraConfig.get().overrides.task))
            validate(cfg)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    from safe_torchrl.trainer import train

    tag_sweep_job()
    try:
        metrics = train(cfg, cfg.resume or HydraConfig.get().runtime.output_dir, resume=bool(cfg.resume))
    except RunOutputError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(3)
    except SafeTorchRLError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    if metrics.get("save_errors"):  # the metrics are written; some weights or plots are not
        print(f"error: some outputs could not be saved (save_errors in metrics.json): {metrics['save_errors']}",
              file=sys.stderr)
        sys.exit(3)
    return metrics.get("test/reward_mean", float("nan"))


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


if __name__ == "__main__":
    main()
