# Safe multi-agent RL on VMAS tasks (navigation and MADDPG by default). Every key is typed by safe_torchrl/config.py.
defaults:
  - config_schema
  - env: navigation
  - algo: maddpg  # before safety: the paper presets set algo.noise on the chosen learner's config
  - safety: soft
  - experiment: default
  # A preset's values specialized to one experiment, where a study chose them (Hydra's "specializing
  # configuration" pattern): conf/specialized/<experiment>_<safety>.yaml, applied when it exists.
  - optional specialized: ${experiment}_${safety}
  - _self_

hydra:
  help:  # python train.py --help
    app_name: safe_torchrl
    template: |-
      safe_torchrl: safe multi-agent RL on VMAS tasks, with a learned safety layer (README.md).

      Usage: python train.py [key=value ...]     one run, into outputs/<date>/<time>_<experiment>_<safety>_seed<seed>/
             python train.py -m [key=a,b ...]    a sweep, into multirun/<date>/<time>/

      Groups (key=option):
        env=navigation|give_way|passage|simple_spread|vmas
                                          the task: the paper's navigation (default), three VMAS tasks, or
                                          any VMAS scenario (env=vmas env.scenario=<name or module:Class>)
        safety=soft|hard|none             soft (default) or hard layer with our rows, or unconstrained
        safety=paper_soft|paper_hard      as the authors' code ran: the paper's rows (no drift, decay, robust rows or
                                          reserve), the noise before the layer, paper_soft without the action box
        safety=lagrangian                 no layer: the Lagrangian baseline (a cost and a multiplier; algo=mappo|ippo)
        algo=maddpg|iddpg|mappo|ippo|masac  the learner: MADDPG (default), independent DDPG, MAPPO, IPPO, MASAC
        experiment=default|smoke|paper_ui|paper_ed|scale
                                          default: 2000 episodes (<= 10 min on 2 cores); smoke: seconds;
                                          paper_*: the paper's case studies, 8000 episodes in 100-episode blocks;
                                          scale: many agents (env.n_agents=10|20), a pairwise model
        hydra/launcher=joblib|submitit_local|submitit_slurm
                                          parallel local jobs, or a cluster (the cluster extra)

      Most used keys:
        seed=3 episodes=2000 collection=frames|episodes test_episodes=100 device=cpu|cuda threads=1 progress=false
        logger=csv|tensorboard|wandb
        env.init=safe|unsafe (UI)  env.disturbance=1.0 (ED)  env.n_agents=3  env.num_envs=100
        safety.constraints=[agent_agent,agent_obstacle,arena] safety.obstacle_margin=null (kinds of rows, margins)
        safety.margin=0.33 safety.rho=500 safety.decay=0.5 safety.robust=true safety.error_margin=0.02
        safety.infeasible=raw|least_violation (hard) algo.noise=before_layer|after_layer (maddpg, iddpg)
        safety.cost_budget=0 safety.lambda_lr=0.05 (lagrangian) algo.epochs=20 algo.minibatch_size=3000 (mappo, ippo)
        safety.model.drift=true safety.differentiable=false safety.solver=batched|cvxpylayers
        test_every=null (4 periodic tests) checkpoint_every=1 resume=<run dir> (continue a run)

      Examples:
        python train.py safety=soft env.init=unsafe seed=3
        python train.py -m hydra/launcher=joblib hydra.launcher.n_jobs=2 safety=none,hard,soft seed=0,1,2
        python train.py resume=outputs/2026-12-16/10-00-00_default_soft_seed0 episodes=4000

      Every key with its default, rule and meaning: docs/CONFIG.md. Every key is typed in
      safe_torchrl/config.py and checked before anything runs. The composed
      config of this command (add overrides to see their effect; --cfg job prints it alone):

      $CONFIG
  callbacks:
    validate:  # every run and every sweep point is validated before anything runs
      _target_: safe_torchrl.callbacks.ValidateOnStart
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
