# @package _global_
# The journal version's stochastic release (its Fig. 10b): GPREPS on ball throwing with Gaussian
# noise of std alpha (7.5 cm, 30 cm/s) on the ball's state at release, alpha = 0, 0.5, 1;
# 3 seeds, 60 real episodes. The model-free half: experiment=throwing_release_noise_reps.
#   gpreps-train -m experiment=throwing_release_noise_gpreps
defaults:
  - override /task: throwing
  - override /algorithm: gpreps
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 60
  progress: false

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/throwing_release_noise_gpreps
  sweeper:
    params:
      task.release_noise: 0.0,0.5,1.0
      seed: 0,1,2
