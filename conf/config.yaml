# gpreps-train: compose one option per group, e.g. `gpreps-train task=cannon algorithm=reps seed=0`.
defaults:
  - _self_                   # first, so that an experiment's values override the ones below
  - task: cannon
  - algorithm: gpreps
  - optional model: ${task}  # conf/model/<task>.yaml: the forward-model graph algorithm=gpreps needs;
                             # optional, so model-free algorithms run a task without one
                             # (model=<name>: another graph, model=null: none)
  - logger: tensorboard
  - experiment: null         # a paper figure's overrides: experiment=<name> (conf/experiment/)

seed: 0

trainer:
  max_episodes: ${algorithm.max_episodes}   # budget of real episodes (default: the algorithm's)
  eval_every: 1          # evaluate the policy mean every this many updates
  progress: true         # progress bar over real episodes
  num_threads: null      # torch intra-op threads (null: torch's default); results repeat exactly
                         # only for the same thread count (round-off grows over the updates)

hydra:
  run:
    dir: outputs/${hydra:runtime.choices.task}/${hydra:runtime.choices.algorithm}/seed${seed}_${now:%Y%m%d-%H%M%S}
  sweep:
    dir: multirun/${now:%Y%m%d-%H%M%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
