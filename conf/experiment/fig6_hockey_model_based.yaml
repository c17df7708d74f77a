# @package _global_
# Paper Fig. 6 (model-based half) on robot hockey: GPREPS and GP direct, 5 seeds, 120 real
# episodes (10 initial + 1 per update: conf/algorithm/gpreps.yaml, gp_direct.yaml).
#   gpreps-train -m experiment=fig6_hockey_model_based
#   then experiment=fig6_hockey_model_free and experiment=fig6_hockey_crkr (the model-free lines)
defaults:
  - override /task: hockey
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 120
  progress: false

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/fig6_hockey_model_based
  sweeper:
    params:
      algorithm: gpreps,gp_direct
      seed: 0,1,2,3,4
