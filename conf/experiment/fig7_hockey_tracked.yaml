# @package _global_
# Paper Fig. 7 (the real-robot experiment, here simulated): GPREPS on robot hockey with tracked
# pucks (30 Hz camera, Butterworth smoothing; d* in [0, 0.6] m: conf/task/hockey_tracked.yaml,
# model conf/model/hockey_tracked.yaml), 5 seeds, 120 real episodes (10 initial + 1 per update).
#   gpreps-train -m experiment=fig7_hockey_tracked
defaults:
  - override /task: hockey_tracked
  - override /algorithm: gpreps
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 120
  progress: false

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/fig7_hockey_tracked
  sweeper:
    params:
      seed: 0,1,2,3,4
