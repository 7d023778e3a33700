# Safe MADDPG on VMAS navigation. Every key is typed by safe_torchrl/config.py.
defaults:
  - config_schema
  - env: navigation
  - safety: soft
  - algo: maddpg
  - experiment: default
  - _self_

hydra:
  callbacks:
    validate:  # every run and every sweep point is validated before anything runs
      _target_: safe_torchrl.config.ValidateOnStart
  job:
    chdir: false
  # A resumed run (resume=<run dir>) continues in its own directory; Hydra's record of the
  # resuming command goes beside the original's instead of over it.
  output_subdir: ${if_set:${resume},".hydra-resumed-${now:%Y-%m-%d_%H-%M-%S}",.hydra}
  run:
    dir: ${if_set:${resume},${resume},"outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${experiment}_${hydra:runtime.choices.safety}_seed${seed}"}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${experiment}_${hydra:runtime.choices.safety}_seed${seed}
  job_logging:
    formatters:
      simple:
        format: "[%(asctime)s][%(name)s][%(levelname)s] %(message)s"
