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
  progress: true         # progress output (false: none): a bar on a terminal, else plain lines
  progress_every_episodes: 50  # without a terminal (Slurm, joblib, CI logs): a line every this
  progress_every_s: 60         # many real episodes or seconds, whichever comes first
  figure_every: 10       # TensorBoard: the task's figure of the policy every this many updates
                         # (0: only the final one, final.png)
  num_threads: 1         # torch intra-op threads (null: torch's default, one per core); one per
                         # run never loses to oversubscription on a shared machine (README:
                         # "Threads"); results repeat exactly only for the same thread count

hydra:
  output_subdir: null        # gpreps-train writes .hydra/ itself, once, after checking a resumed run
  callbacks:                 # a sweep lists its failed jobs at the end (gpreps/cli.py)
    sweep_summary:
      _target_: gpreps.cli.SweepSummary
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
