# @package _global_
# Paper Table 2 (model-free REPS line) on the 4-link pendulum: 20 real episodes per update, 3000
# episodes (the paper's REPS needed ~4000 s of experience for -1.5), 5 seeds, evaluated every 5
# updates.
#   gpreps-train -m experiment=table2_pendulum_reps
defaults:
  - override /task: pendulum
  - override /algorithm: reps
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 3000
  eval_every: 5
  progress: false
  num_threads: 1

hydra:
  launcher:
    n_jobs: 1
  sweep:
    dir: multirun/table2_pendulum_reps
  sweeper:
    params:
      seed: 0,1,2,3,4
