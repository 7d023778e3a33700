hydra:
  run:
    dir: ${if_set:${resume},${resume},"outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${experiment}_${hydra:runtime.choices.safety}_seed${seed}"}
  sweep:
    dir: multirun/issue25/give_way_fix
    subdir: ${hydra.job.num}_${experiment}_${hydra:runtime.choices.safety}_seed${seed}
  launcher:
    _target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
    n_jobs: 2
    backend: null
    prefer: processes
    require: null
    verbose: 0
    timeout: null
    pre_dispatch: 2*n_jobs
    batch_size: auto
    temp_folder: null
    max_nbytes: null
    mmap_mode: r
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: safe_torchrl
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: "safe_torchrl: safe multi-agent RL on VMAS tasks, with a learned safety\
      \ layer (README.md).\n\nUsage: python train.py [key=value ...]     one run,\
      \ into outputs/<date>/<time>_<experiment>_<safety>_seed<seed>/\n       python\
      \ train.py -m [key=a,b ...]    a sweep, into multirun/<date>/<time>/\n\nGroups\
      \ (key=option):\n  env=navigation|give_way|passage|simple_spread|vmas\n    \
      \                                the task: the paper's navigation (default),\
      \ three VMAS tasks, or\n                                    any VMAS scenario\
      \ (env=vmas env.scenario=<name or module:Class>)\n  safety=soft|hard|none  \
      \           soft (default) or hard layer with our rows, or unconstrained\n \
      \ safety=paper_soft|paper_hard      as the authors' code ran: the paper's rows\
      \ (no drift, decay, robust rows or\n                                    reserve),\
      \ the noise before the layer, paper_soft without the action box\n  safety=lagrangian\
      \                 no layer: the Lagrangian baseline (a cost and a multiplier;\
      \ algo=mappo|ippo)\n  algo=maddpg|iddpg|mappo|ippo|masac  the learner: MADDPG\
      \ (default), independent DDPG, MAPPO, IPPO, MASAC\n  experiment=default|smoke|paper_ui|paper_ed|scale\n\
      \                                    default: 2000 episodes (<= 10 min on 2\
      \ cores); smoke: seconds;\n                                    paper_*: the\
      \ paper's case studies at 8000 episodes;\n                                 \
      \   scale: many agents (env.n_agents=10|20), a pairwise model\n  hydra/launcher=joblib|submitit_local|submitit_slurm\n\
      \                                    parallel local jobs, or a cluster (the\
      \ cluster extra)\n\nMost used keys:\n  seed=3 episodes=2000 test_episodes=100\
      \ device=cpu|cuda threads=1 progress=false logger=csv|tensorboard|wandb\n  env.init=safe|unsafe\
      \ (UI)  env.disturbance=1.0 (ED)  env.n_agents=3  env.num_envs=100\n  safety.constraints=[agent_agent,agent_obstacle,arena]\
      \ safety.obstacle_margin=null (kinds of rows, margins)\n  safety.margin=0.33\
      \ safety.rho=500 safety.decay=0.5 safety.robust=true safety.error_margin=0.02\n\
      \  safety.infeasible=raw|least_violation (hard) algo.noise=before_layer|after_layer\
      \ (maddpg, iddpg)\n  safety.cost_budget=0 safety.lambda_lr=0.05 (lagrangian)\
      \ algo.epochs=20 algo.minibatch_size=3000 (mappo, ippo)\n  safety.model.drift=true\
      \ safety.differentiable=false safety.solver=batched|cvxpylayers\n  test_every=null\
      \ (4 periodic tests) checkpoint_every=1 resume=<run dir> (continue a run)\n\n\
      Examples:\n  python train.py safety=soft env.init=unsafe seed=3\n  python train.py\
      \ -m hydra/launcher=joblib hydra.launcher.n_jobs=2 safety=none,hard,soft seed=0,1,2\n\
      \  python train.py resume=outputs/2026-12-16/10-00-00_default_soft_seed0 episodes=4000\n\
      \nEvery key with its default, rule and meaning: docs/CONFIG.md. Every key is\
      \ typed in\nsafe_torchrl/config.py and checked before anything runs. The composed\n\
      config of this command (add overrides to see their effect; --cfg job prints\
      \ it alone):\n\n$CONFIG"
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    validate:
      _target_: safe_torchrl.callbacks.ValidateOnStart
  output_subdir: ${if_set:${resume},".hydra-resumed-${now:%Y-%m-%d_%H-%M-%S}",.hydra}
  overrides:
    hydra:
    - hydra/launcher=joblib
    - hydra.launcher.n_jobs=2
    - hydra.sweep.dir=multirun/issue25/give_way_fix
    - hydra.mode=MULTIRUN
    task:
    - env=give_way
    - safety=none,hard,soft
    - seed=0,1,2
    - episodes=1000
    - threads=1
    - progress=false
  job:
    name: train
    chdir: false
    override_dirname: env=give_way,episodes=1000,progress=false,safety=none,hard,soft,seed=0,1,2,threads=1
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /tmp/study_gw
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /tmp/study_gw/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      experiment: default
      safety: soft
      algo: maddpg
      env: give_way
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: joblib
      hydra/output: default
  verbose: false
env:
  task: vmas
  scenario: give_way
  scenario_kwargs: {}
  n_agents: null
  init: safe
  disturbance: 0.0
  max_steps: 200
  num_envs: 100
  agent_radius: 0.15
  u_multiplier: 5.0
  max_speed: 0.2
  collision_penalty: 0.2
  goal_tolerance: 0.02
  safe_separation: 0.51
  spawn_half_width: null
safety:
  strategy: soft
  constraints:
  - agent_agent
  - agent_obstacle
  margin: null
  obstacle_margin: null
  arena_margin: null
  obstacle_k: 4
  rho: 5000.0
  action_box: true
  solver: batched
  infeasible: raw
  decay: 0.5
  robust: true
  error_margin: 0.02
  static_error_margin: 0.0
  static_decay: null
  differentiable: false
  cost_budget: 0.0
  lambda_init: 0.0
  lambda_lr: 0.05
  neighbours:
    k: null
    radius: null
    unordered: false
  model:
    kind: pairwise
    fit_agents: null
    pairwise_hidden: 64
    episodes: 1000
    steps_per_episode: 199
    num_envs: 500
    hidden: 10
    drift: true
    lr: 0.002
    batch_size: 256
    epochs: 20
    patience: 5
    val_fraction: 0.1
    seed: 0
    cache_dir: ${oc.env:SAFE_TORCHRL_CACHE,'~/.cache/safe_torchrl'}
    lock_timeout_s: 3600.0
algo:
  name: maddpg
  actor_hidden:
  - 100
  - 100
  critic_hidden:
  - 500
  - 500
  actor_lr: 0.0001
  critic_lr: 0.001
  gamma: 0.99
  tau: 0.01
  batch_size: 128
  buffer_size: 30000
  updates_per_iteration: 50
  ou_theta: 0.15
  ou_sigma_init: 0.7
  ou_sigma_end: 0.05
  max_grad_norm: 1.0
  noise: before_layer
experiment: default
episodes: 1000
test_episodes: 100
test_every: null
checkpoint_every: 1
resume: null
test_episodes_periodic: 20
seed: 0
device: cpu
threads: 1
logger: csv
progress: false
