# @package _global_
# The journal version's stochastic release (its Fig. 10b), model-free half: contextual REPS on
# ball throwing with release noise alpha = 0, 0.5, 1; 3 seeds, 5000 real episodes, evaluated
# every 10 updates.
#   gpreps-train -m experiment=throwing_release_noise_reps
defaults:
  - override /task: throwing
  - override /algorithm: reps
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 5000
  eval_every: 10
  progress: false

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/throwing_release_noise_reps
  sweeper:
    params:
      task.release_noise: 0.0,0.5,1.0
      seed: 0,1,2
