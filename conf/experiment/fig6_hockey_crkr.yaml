# @package _global_
# Paper Fig. 6 (model-free half, CrKR) on robot hockey: cost-regularized kernel regression, 5 seeds,
# 2000 real episodes (20 initial + 20 per update: conf/algorithm/crkr.yaml). Evaluated every 10
# updates (200 episodes). A file of its own because its budget differs from REPS's
# (experiment=fig6_hockey_model_free): one sweep sets one trainer.max_episodes for all its runs.
#   gpreps-train -m experiment=fig6_hockey_crkr
defaults:
  - override /task: hockey
  - override /algorithm: crkr
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 2000
  eval_every: 10
  progress: false

hydra:
  launcher:
    n_jobs: 1
  sweep:
    dir: multirun/fig6_hockey_crkr
  sweeper:
    params:
      seed: 0,1,2,3,4
