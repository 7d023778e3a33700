"""The Hydra callback that checks every run and every sweep point before anything runs
(``hydra.callbacks.validate`` in conf/config.yaml)."""
from __future__ import annotations

import sys
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from safe_torchrl.config import validate
from safe_torchrl.resume import resume_config


class ValidateOnStart(Callback):
    """Hydra callback (``hydra.callbacks`` in conf/config.yaml): validate before anything runs.

    A single run is checked before Hydra creates its run directory, so a refused run leaves
    none, and a refused resume leaves the run's directory as it was. A sweep composes and
    checks *every* point before the first job is launched (locally or on a cluster launcher),
    and names each bad point.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            validate(config)
            if config.resume:  # the checkpoint and the overrides, before Hydra writes into the run's directory
                validate(resume_config(config, list(config.hydra.overrides.task)))
        except ValueError as error:
            _refuse(str(error))

    def on_multirun_start(self, config: DictConfig, config_name: str | None = None, **kwargs: Any) -> None:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.global_hydra import GlobalHydra
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from hydra.types import RunMode

        hydra = GlobalHydra.instance().hydra
        arguments = [f"{k}={v}" for k, v in (OmegaConf.select(config, "hydra.sweeper.params") or {}).items()]
        arguments += list(config.hydra.overrides.task)
        overrides = OverridesParser.create(config_loader=hydra.config_loader).parse_overrides(arguments)
        errors = []
        for batch in BasicSweeper.split_arguments(overrides, None):
            for point in batch:
                try:
                    validate(hydra.compose_config(config_name, point, run_mode=RunMode.RUN))
                except ValueError as error:
                    errors.append(f"  point {' '.join(point)}: {error}")
        if errors:
            _refuse(f"{len(errors)} sweep point(s) refused, no job started:\n" + "\n".join(errors))


def _refuse(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)
