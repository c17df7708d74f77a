# @package _global_
# Paper Fig. 3 (model-free half): REPS + extra context on ball throwing, 3 seeds, 2000 real episodes
# (each outcome re-scored for 10 sampled contexts). Evaluated every 5 updates.
#   gpreps-train -m experiment=fig3_throwing_extra_context
defaults:
  - override /task: throwing
  - override /algorithm: reps_extra_context
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 2000
  eval_every: 5
  progress: false

hydra:
  launcher:
    n_jobs: 1
  sweep:
    dir: multirun/fig3_throwing_extra_context
  sweeper:
    params:
      seed: 0,1,2
