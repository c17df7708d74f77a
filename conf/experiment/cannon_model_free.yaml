# @package _global_
# Issue 2's learning curves: REPS vs REPS + extra context vs CrKR on the cannon, 5 seeds.
#   gpreps-train -m experiment=cannon_model_free
#   python experiments/aggregate.py multirun/cannon_model_free --name cannon_model_free
defaults:
  - override /task: cannon
  - override /logger: tensorboard
  - override /hydra/launcher: joblib   # local, parallel


trainer:
  max_episodes: 1000
  progress: false

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/cannon_model_free
  sweeper:
    params:
      algorithm: reps,reps_extra_context,crkr
      seed: 0,1,2,3,4
