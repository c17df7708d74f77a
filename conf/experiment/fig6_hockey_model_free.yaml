# @package _global_
# Paper Fig. 6 (model-free half, REPS) on robot hockey: contextual REPS, 5 seeds, 10000 real
# episodes (20 initial + 20 per update: conf/algorithm/reps.yaml). Evaluated every 10 updates
# (200 episodes). CrKR has a smaller budget: experiment=fig6_hockey_crkr.
#   gpreps-train -m experiment=fig6_hockey_model_free
defaults:
  - override /task: hockey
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
    dir: multirun/fig6_hockey_model_free
  sweeper:
    params:
      seed: 0,1,2,3,4
