# @package _global_
# Paper Fig. 3 (model-free half): contextual REPS on ball throwing, 3 seeds, 10000 real episodes
# (the paper's REPS needs >= 5000). Evaluated every 10 updates (200 episodes).
#   gpreps-train -m experiment=fig3_throwing_reps
defaults:
  - override /task: throwing
  - override /algorithm: reps
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 10000
  eval_every: 10
  progress: false

hydra:
  launcher:
    n_jobs: 1
  sweep:
    dir: multirun/fig3_throwing_reps
  sweeper:
    params:
      seed: 0,1,2
