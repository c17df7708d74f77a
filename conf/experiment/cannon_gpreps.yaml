# @package _global_
# Issue 3's curves: GPREPS and GP direct on the cannon (5 seeds), to put beside
# experiment=cannon_model_free (REPS, REPS + extra context, CrKR).
#   gpreps-train -m experiment=cannon_gpreps
#   python experiments/aggregate.py multirun/cannon_gpreps --name cannon_gpreps
defaults:
  - override /task: cannon
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 40
  progress: false

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/cannon_gpreps
  sweeper:
    params:
      algorithm: gpreps,gp_direct
      seed: 0,1,2,3,4
